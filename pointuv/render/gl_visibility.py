"""Visibility by the GL rasteriser, with the pixels it cannot decide marked for an exact ray cast.

Two draws per view into an offscreen EGL context (PyOpenGL, OpenGL 4.1 core):
  1. the visibility buffer: every triangle drawn with a depth test into an integer target that
     holds `gl_PrimitiveID + 1` (0 = background) at each pixel centre; no antialiasing, no
     lighting;
  2. the rivals: every triangle, grown by `margin_px` pixels in the image plane (its edges
     moved out, or a triangle around its screen bounding box, each fragment kept when the pixel
     centre lies within the margin of the triangle), minus the pixel's own visible triangle,
     keeping the smallest lower bound on the triangle's depth at the pixel centre (the depth of
     its plane along the pixel ray, less a relative 1e-4, never below its nearest corner's depth).
A rasteriser decides coverage on a snapped grid (`GL_SUBPIXEL_BITS`), so a triangle it finds at a
pixel centre can differ from the exact intersection only where the centre lies within a snap of
some triangle's edge, and it can prefer the wrong one of two surfaces only where their depths
agree to its depth precision. `pointuv.render.gbuffer` marks a covered pixel uncertain when its
centre lies within the margin of its triangle's edge (exact, float64) or a rival's depth bound is
not behind the surface point found, and an empty pixel when it has any rival; every other pixel
sees the same triangle as the exact ray cast. The margin is four snaps, so no rival can hide.

The context is created once per process (again after a fork) and kept; without EGL,
`GLUnavailable` is raised and callers fall back to ray casting every pixel.
"""

from __future__ import annotations

import ctypes
import os
import threading
from dataclasses import dataclass

import numpy as np

from pointuv.errors import PointUVError

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

DEPTH_MARGIN = 1e-4  # relative slack of the rivals' depth bound (float32 plane depth: ~1e-6)
NO_RIVAL = np.inf  # rival depth of a pixel no other triangle comes near


class GLUnavailable(PointUVError, RuntimeError):
    """No offscreen GL context could be opened (EGL missing or not working)."""


_VISIBILITY_VS = """
#version 410 core
layout(location = 0) in vec3 position;
uniform mat4 mvp;
void main() { gl_Position = mvp * vec4(position, 1.0); }
"""

_VISIBILITY_FS = """
#version 410 core
layout(location = 0) out uint face;
void main() { face = uint(gl_PrimitiveID) + 1u; }
"""

_RIVALS_VS = """
#version 410 core
layout(location = 0) in vec3 p0;
layout(location = 1) in vec3 p1;
layout(location = 2) in vec3 p2;
layout(location = 3) in vec4 plane;   // camera space: unit normal n and n.x of the plane's points
uniform mat4 view;          // world -> camera (camera looks down -z)
uniform float focal;        // pixels per unit of the z = -1 image plane
uniform float half_res;     // resolution / 2
uniform float pad;          // in pixels: the margin plus the drawn triangle's own snap
uniform mat4 proj;          // the visibility draw's projection (its depth buffer is tested)
flat out vec2 s0; flat out vec2 s1; flat out vec2 s2;
flat out vec3 plane_n; flat out float plane_c; flat out float zmin;
flat out uint face;
// a triangle holding the unit square strictly inside (its far corner at 0.8 of the hypotenuse)
const vec2 corners[3] = vec2[](vec2(0, 0), vec2(2.5, 0), vec2(0, 2.5));
vec2 screen(vec3 c) { return half_res + focal * c.xy / (-c.z); }
vec2 outward(vec2 a, vec2 b, float orient) { vec2 e = normalize(b - a); return orient * vec2(e.y, -e.x); }
void main() {
    vec3 c0 = (view * vec4(p0, 1.0)).xyz, c1 = (view * vec4(p1, 1.0)).xyz, c2 = (view * vec4(p2, 1.0)).xyz;
    s0 = screen(c0); s1 = screen(c1); s2 = screen(c2);
    plane_n = plane.xyz;
    plane_c = plane.w;
    zmin = min(-c0.z, min(-c1.z, -c2.z));
    face = uint(gl_InstanceID) + 1u;
    // the triangle with each edge moved out by `pad` (vertex i moves by pad (n_a + n_b) / (1 + n_a.n_b)
    // for the unit outward normals of its two edges); a needle or degenerate triangle, whose
    // mitres would be long, is drawn as a triangle around its screen bounding box grown by `pad`
    vec2 p;
    float area = (s1.x - s0.x) * (s2.y - s0.y) - (s1.y - s0.y) * (s2.x - s0.x);
    float orient = area >= 0.0 ? 1.0 : -1.0;
    bool mitred = abs(area) > 1e-6 && min(distance(s0, s1), min(distance(s1, s2), distance(s2, s0))) > 0.0;
    vec2 n01 = mitred ? outward(s0, s1, orient) : vec2(0.0), n12 = mitred ? outward(s1, s2, orient) : vec2(0.0),
         n20 = mitred ? outward(s2, s0, orient) : vec2(0.0);
    float c0m = 1.0 + dot(n20, n01), c1m = 1.0 + dot(n01, n12), c2m = 1.0 + dot(n12, n20);
    mitred = mitred && min(c0m, min(c1m, c2m)) > 1e-3;
    if (mitred) {
        if (gl_VertexID == 0) p = s0 + pad * (n20 + n01) / c0m;
        else if (gl_VertexID == 1) p = s1 + pad * (n01 + n12) / c1m;
        else p = s2 + pad * (n12 + n20) / c2m;
    } else {
        vec2 lo = min(s0, min(s1, s2)) - pad, hi = max(s0, max(s1, s2)) + pad;
        p = lo + (hi - lo) * corners[gl_VertexID];
    }
    // drawn at the triangle's nearest corner, pulled in by 1e-3: the depth test against
    // the visibility depth then drops only triangles wholly behind the visible surface
    vec4 z = proj * vec4(0.0, 0.0, -zmin * (1.0 - 1e-3), 1.0);
    gl_Position = vec4(p / half_res - 1.0, z.z / z.w, 1.0);
}
"""

_EARLY_TESTS = """#version 410 core
#extension GL_ARB_shader_image_load_store : require
layout(early_fragment_tests) in;
"""

_RIVALS_FS = """
#version 410 core
uniform usampler2D visible;
uniform float focal, half_res, margin, depth_margin;
layout(location = 0) out float rival;
flat in vec2 s0; flat in vec2 s1; flat in vec2 s2;
flat in vec3 plane_n; flat in float plane_c; flat in float zmin;
flat in uint face;
float cross2(vec2 a, vec2 b) { return a.x * b.y - a.y * b.x; }
float segment_distance(vec2 p, vec2 a, vec2 b) {
    vec2 ab = b - a;
    float l = dot(ab, ab);
    float t = l > 0.0 ? clamp(dot(p - a, ab) / l, 0.0, 1.0) : 0.0;
    return length(p - a - t * ab);
}
// signed distance of p from the line a -> b, positive on the inside of a triangle of `orient`
float edge_distance(vec2 p, vec2 a, vec2 b, float orient) {
    float l = length(b - a);
    return l > 0.0 ? orient * cross2(b - a, p - a) / l : -1e30;
}
void main() {
    if (texelFetch(visible, ivec2(gl_FragCoord.xy), 0).r == face) discard;
    vec2 p = gl_FragCoord.xy;
    float near = min(segment_distance(p, s0, s1), min(segment_distance(p, s1, s2), segment_distance(p, s2, s0)));
    float area = cross2(s1 - s0, s2 - s0);
    float orient = area >= 0.0 ? 1.0 : -1.0;
    float inside = min(edge_distance(p, s0, s1, orient),
                       min(edge_distance(p, s1, s2, orient), edge_distance(p, s2, s0, orient)));
    if (near > margin && (area == 0.0 || inside < -margin)) discard;
    vec3 d = vec3((p - half_res) / focal, -1.0);
    float nd = dot(plane_n, d);
    float bound = zmin;
    // the plane's depth along the pixel ray where it is well conditioned (float32 error under
    // 1e-5 relative), else the nearest corner's depth
    if (abs(nd) > 1e-2 * length(d)) bound = max(zmin, plane_c / nd * (1.0 - depth_margin));
    rival = bound;          // blended with MIN
}
"""


@dataclass
class ViewVisibility:
    """One view as the rasteriser sees it (row-major, row 0 at the top, like `Camera.rays`).

    Attributes:
        face: (H*W,) int64 triangle index whose interior holds the pixel centre, -1 = none.
        rival_depth: (H*W,) float64 lower bound on the camera-space depth at the pixel centre of
            any other triangle within `margin_px` of it; `NO_RIVAL` (inf) where there is none.
    """

    face: np.ndarray
    rival_depth: np.ndarray


def load_before_gl() -> None:
    """Load torch's compiler stack (and with it triton's LLVM) before a GL driver is loaded.

    Mesa's software rasteriser brings its own LLVM; triton's shared library, loaded after it in
    the same process (torch imports it lazily, e.g. when an optimiser is built), crashes the
    process. Loaded in this order, both work.
    """
    import torch._dynamo  # noqa: F401  (the import is the point)


class _Context:
    """An EGL context with the two programs; one per process."""

    def __init__(self):
        load_before_gl()
        try:
            from pyrender.platforms.egl import EGLPlatform  # deferred: needs libEGL at import

            self.platform = EGLPlatform(1, 1)
            self.platform.init_context()
            self.platform.make_current()
            from OpenGL import GL  # deferred: PyOpenGL binds its platform on first import

            self.gl = GL
            self.visibility = self._program(_VISIBILITY_VS, _VISIBILITY_FS)
            try:  # depth-test the rivals before shading them (the shader discards, which may defer it)
                self.rivals = self._program(_RIVALS_VS, _RIVALS_FS.replace("#version 410 core\n", _EARLY_TESTS, 1))
            except GLUnavailable:
                self.rivals = self._program(_RIVALS_VS, _RIVALS_FS)
            self.subpixel_bits = int(GL.glGetIntegerv(GL.GL_SUBPIXEL_BITS))
        except GLUnavailable:
            raise
        except Exception as e:  # platform errors come from several layers (ctypes, EGL, GL)
            raise GLUnavailable(f"no offscreen GL context ({type(e).__name__}: {e})") from None
        self.pid = os.getpid()
        self.targets: dict[int, tuple] = {}

    def _program(self, vs: str, fs: str) -> int:
        GL = self.gl
        prog = GL.glCreateProgram()
        for src, kind in ((vs, GL.GL_VERTEX_SHADER), (fs, GL.GL_FRAGMENT_SHADER)):
            sh = GL.glCreateShader(kind)
            GL.glShaderSource(sh, src)
            GL.glCompileShader(sh)
            if not GL.glGetShaderiv(sh, GL.GL_COMPILE_STATUS):
                raise GLUnavailable(f"GL shader does not compile: {GL.glGetShaderInfoLog(sh).decode(errors='replace')}")
            GL.glAttachShader(prog, sh)
        GL.glLinkProgram(prog)
        if not GL.glGetProgramiv(prog, GL.GL_LINK_STATUS):
            raise GLUnavailable(f"GL program does not link: {GL.glGetProgramInfoLog(prog).decode(errors='replace')}")
        return prog

    def _targets(self, resolution: int) -> tuple:
        """(visibility framebuffer, its id texture, rivals framebuffer), made once per resolution;
        both framebuffers share one depth buffer (the rivals draw tests against the visibility depth)."""
        if resolution in self.targets:
            return self.targets[resolution]
        GL, r = self.gl, resolution
        depth = GL.glGenRenderbuffers(1)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, depth)
        GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_DEPTH_COMPONENT32F, r, r)
        ids = GL.glGenTextures(1)
        GL.glBindTexture(GL.GL_TEXTURE_2D, ids)
        GL.glTexImage2D(GL.GL_TEXTURE_2D, 0, GL.GL_R32UI, r, r, 0, GL.GL_RED_INTEGER, GL.GL_UNSIGNED_INT, None)
        GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MIN_FILTER, GL.GL_NEAREST)
        GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MAG_FILTER, GL.GL_NEAREST)
        rival = GL.glGenRenderbuffers(1)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, rival)
        GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_R32F, r, r)
        fbos = []
        for colour in (ids, rival):
            fbo = GL.glGenFramebuffers(1)
            GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fbo)
            GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER, depth)
            if colour == ids:
                GL.glFramebufferTexture2D(GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_TEXTURE_2D, ids, 0)
            else:
                GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER, rival)
            GL.glDrawBuffers(1, [GL.GL_COLOR_ATTACHMENT0])
            GL.glReadBuffer(GL.GL_COLOR_ATTACHMENT0)
            status = GL.glCheckFramebufferStatus(GL.GL_FRAMEBUFFER)
            if status != GL.GL_FRAMEBUFFER_COMPLETE:
                raise GLUnavailable(f"GL framebuffer incomplete (status {status:#x})")
            fbos.append(fbo)
        self.targets[resolution] = (fbos[0], ids, fbos[1])
        return self.targets[resolution]


_lock = threading.Lock()
_context: _Context | None = None


def context() -> _Context:
    """The process's GL context (created on first use; raises `GLUnavailable`)."""
    global _context
    if _context is None or _context.pid != os.getpid():
        _context = _Context()
    return _context


def margin_px() -> float:
    """The uncertainty margin in pixels: four snaps of the rasteriser's sub-pixel grid."""
    return 4.0 * 2.0 ** -context().subpixel_bits


def _uniform(GL, prog, name):
    return GL.glGetUniformLocation(prog, name)


def render_views(
    vertices: np.ndarray,
    faces: np.ndarray,
    views: list[np.ndarray],
    planes: list[np.ndarray],
    focal: list[float],
    resolution: int,
) -> list[ViewVisibility]:
    """Both draws for each view.

    Args:
        vertices: (V, 3) float world positions; faces: (F, 3) int (F < 2^32 - 1).
        views: per view the (4, 4) float64 world-to-camera matrix; every vertex must lie in front
            of the camera (camera-space z < 0).
        planes: per view (F, 4) float: each triangle's plane in camera space, unit normal n and
            n.x for its points x (0 for a degenerate triangle), computed in float64 (the rivals'
            depth bound divides by it).
        focal: per view the pixels per unit of the z = -1 image plane (resolution / (2 tan(fovy / 2))).
        resolution: image side.

    Returns:
        one `ViewVisibility` per view.
    """
    from OpenGL.error import GLError  # deferred: PyOpenGL is loaded only where a GL context is used

    global _context
    with _lock:
        ctx = context()
        try:
            ctx.platform.make_current()
        except (AssertionError, GLError):  # pyrender asserts eglMakeCurrent's result; PyOpenGL raises
            # another renderer of this process (pyrender's OffscreenRenderer.delete) terminated the
            # shared EGL display under this context: a new context initialises the display again
            _context = None
            ctx = context()
            try:
                ctx.platform.make_current()
            except (AssertionError, GLError) as e:  # the caller ray-casts instead (exact either way)
                raise GLUnavailable(f"the EGL context can no longer be made current ({type(e).__name__})") from e
        return _render(
            ctx, np.asarray(vertices, np.float32), np.asarray(faces, np.uint32), views, planes, focal, resolution
        )


def _render(ctx: _Context, vertices, faces, views, planes, focal, resolution) -> list[ViewVisibility]:
    """Per view, the visibility buffer (which triangle each pixel sees) and the rival bound (the
    nearest depth of another triangle grown by the margin) read back from the GPU."""
    GL, r = ctx.gl, resolution
    fbo_ids, ids_tex, fbo_rivals = ctx._targets(r)
    margin = margin_px()
    vao = GL.glGenVertexArrays(2)
    bufs = GL.glGenBuffers(4)
    try:
        _upload_mesh(GL, vao, bufs, vertices, faces)
        GL.glViewport(0, 0, r, r)
        GL.glDisable(GL.GL_CULL_FACE)
        GL.glDisable(GL.GL_MULTISAMPLE)
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 4)
        out = []
        for view, plane, f in zip(views, planes, focal):
            depth = -(vertices.astype(np.float64) @ view[:3, :3].T + view[:3, 3])[:, 2]
            proj = _perspective(f, r, 0.5 * float(depth.min()), 2.0 * float(depth.max()))
            visible = _draw_visibility(ctx, fbo_ids, vao[0], faces, proj @ view, r)
            rival = _draw_rivals(ctx, fbo_rivals, ids_tex, vao[1], bufs[3], len(faces), view, proj, plane, f, margin, r)
            out.append(
                ViewVisibility(
                    face=visible[::-1].reshape(-1).astype(np.int64) - 1,
                    rival_depth=np.where(rival < np.finfo(np.float32).max, rival, NO_RIVAL),
                )
            )
        return out
    finally:
        GL.glBindVertexArray(0)
        GL.glDeleteBuffers(4, bufs)
        GL.glDeleteVertexArrays(2, vao)


def _upload_mesh(GL, vao, bufs, vertices: np.ndarray, faces: np.ndarray) -> None:
    """The two vertex arrays: `vao[0]` indexed triangles (the visibility draw), `vao[1]` one
    instance per triangle with its corners (F, 9) as instance attributes and a per-instance
    plane buffer (`bufs[3]`, filled per view) for the rivals draw."""
    corners = np.ascontiguousarray(vertices[faces].reshape(len(faces), 9))
    # visibility draw: indexed triangles
    GL.glBindVertexArray(vao[0])
    GL.glBindBuffer(GL.GL_ARRAY_BUFFER, bufs[0])
    GL.glBufferData(GL.GL_ARRAY_BUFFER, vertices.nbytes, vertices, GL.GL_STATIC_DRAW)
    GL.glEnableVertexAttribArray(0)
    GL.glVertexAttribPointer(0, 3, GL.GL_FLOAT, GL.GL_FALSE, 12, ctypes.c_void_p(0))
    GL.glBindBuffer(GL.GL_ELEMENT_ARRAY_BUFFER, bufs[1])
    GL.glBufferData(GL.GL_ELEMENT_ARRAY_BUFFER, faces.nbytes, faces, GL.GL_STATIC_DRAW)
    # rivals draw: one instance (a grown screen triangle) per triangle, corners as instance attributes
    GL.glBindVertexArray(vao[1])
    GL.glBindBuffer(GL.GL_ARRAY_BUFFER, bufs[2])
    GL.glBufferData(GL.GL_ARRAY_BUFFER, corners.nbytes, corners, GL.GL_STATIC_DRAW)
    for k in range(3):
        GL.glEnableVertexAttribArray(k)
        GL.glVertexAttribPointer(k, 3, GL.GL_FLOAT, GL.GL_FALSE, 36, ctypes.c_void_p(12 * k))
        GL.glVertexAttribDivisor(k, 1)
    GL.glBindBuffer(GL.GL_ARRAY_BUFFER, bufs[3])
    GL.glBufferData(GL.GL_ARRAY_BUFFER, 16 * len(faces), None, GL.GL_STREAM_DRAW)
    GL.glEnableVertexAttribArray(3)
    GL.glVertexAttribPointer(3, 4, GL.GL_FLOAT, GL.GL_FALSE, 16, ctypes.c_void_p(0))
    GL.glVertexAttribDivisor(3, 1)


def _draw_visibility(ctx: _Context, fbo_ids, vao, faces: np.ndarray, mvp: np.ndarray, r: int) -> np.ndarray:
    """1. The visibility buffer: (R, R) uint32, face index + 1 per pixel (0: background), rows bottom-up."""
    GL = ctx.gl
    GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fbo_ids)
    GL.glDisable(GL.GL_BLEND)
    GL.glDepthFunc(GL.GL_LESS)
    GL.glDepthMask(GL.GL_TRUE)
    GL.glClearBufferuiv(GL.GL_COLOR, 0, np.zeros(4, np.uint32))
    GL.glClear(GL.GL_DEPTH_BUFFER_BIT)
    GL.glUseProgram(ctx.visibility)
    GL.glUniformMatrix4fv(_uniform(GL, ctx.visibility, "mvp"), 1, GL.GL_TRUE, mvp.astype(np.float32))
    GL.glBindVertexArray(vao)
    GL.glDrawElements(GL.GL_TRIANGLES, faces.size, GL.GL_UNSIGNED_INT, ctypes.c_void_p(0))
    visible = np.empty((r, r), np.uint32)
    GL.glReadPixels(0, 0, r, r, GL.GL_RED_INTEGER, GL.GL_UNSIGNED_INT, visible)
    return visible


def _draw_rivals(
    ctx: _Context, fbo_rivals, ids_tex, vao, plane_buf, n_faces: int, view, proj, plane, f: float, margin, r: int
) -> np.ndarray:
    """2. The rivals: tested against the visibility depth (not written), the smallest bound kept;
    (R * R,) float64 per pixel, top-down rows, float32 max where no rival reaches it."""
    GL = ctx.gl
    GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fbo_rivals)
    GL.glClearBufferfv(GL.GL_COLOR, 0, np.full(4, np.finfo(np.float32).max, np.float32))
    GL.glDepthFunc(GL.GL_LEQUAL)
    GL.glDepthMask(GL.GL_FALSE)
    GL.glEnable(GL.GL_BLEND)
    GL.glBlendEquation(GL.GL_MIN)
    p = ctx.rivals
    GL.glUseProgram(p)
    GL.glActiveTexture(GL.GL_TEXTURE0)
    GL.glBindTexture(GL.GL_TEXTURE_2D, ids_tex)
    GL.glUniform1i(_uniform(GL, p, "visible"), 0)
    GL.glUniformMatrix4fv(_uniform(GL, p, "view"), 1, GL.GL_TRUE, np.asarray(view, np.float32))
    GL.glUniformMatrix4fv(_uniform(GL, p, "proj"), 1, GL.GL_TRUE, proj.astype(np.float32))
    for name, value in (
        ("focal", f),
        ("half_res", r / 2.0),
        ("pad", 2.0 * margin),
        ("margin", margin),
        ("depth_margin", DEPTH_MARGIN),
    ):
        GL.glUniform1f(_uniform(GL, p, name), value)
    GL.glBindVertexArray(vao)
    plane = np.ascontiguousarray(plane, np.float32)
    GL.glBindBuffer(GL.GL_ARRAY_BUFFER, plane_buf)
    GL.glBufferSubData(GL.GL_ARRAY_BUFFER, 0, plane.nbytes, plane)
    GL.glDrawArraysInstanced(GL.GL_TRIANGLES, 0, 3, n_faces)
    rival = np.empty((r, r), np.float32)
    GL.glReadPixels(0, 0, r, r, GL.GL_RED, GL.GL_FLOAT, rival)
    return rival[::-1].reshape(-1).astype(np.float64)


def _perspective(focal: float, resolution: int, znear: float, zfar: float) -> np.ndarray:
    """(4, 4) OpenGL projection whose image plane maps `focal` pixels per unit, square pixels."""
    s = 2.0 * focal / resolution
    m = np.zeros((4, 4))
    m[0, 0] = m[1, 1] = s
    m[2, 2] = (zfar + znear) / (znear - zfar)
    m[2, 3] = 2.0 * zfar * znear / (znear - zfar)
    m[3, 2] = -1.0
    return m
