"""Offscreen GL rasterisation with pyrender: face-id images and direct textured renders.

Two jobs, both single-sample (the protocol has no antialiasing):
  * `face_ids`: which triangle each pixel centre sees, by drawing every face in a flat colour
    that encodes its index (24 bits: up to 16.7 M faces). `pointuv.render.gbuffer` turns the ids
    into exact surface points; this is the fast G-buffer backend.
  * `render_textured`: the textured mesh drawn directly by GL with an unlit material, linear
    filtering, no mipmaps, clamp-to-edge: the independent renderer the G-buffer lookup is
    checked against, and the "naive" path of the evaluation benchmark.

pyrender always renders into a 4x multisample framebuffer and resolves it, which blends face
colours (garbage ids) and antialiases silhouettes. While one of our renders runs, the sample
count pyrender asks for is replaced by 0 (a single-sample buffer); nothing else of pyrender
changes and other users of pyrender are unaffected outside the call.

Needs offscreen GL: `PYOPENGL_PLATFORM=egl` (set here if unset, before pyrender is imported).
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterator, Sequence

import numpy as np

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import pyrender  # noqa: E402
import pyrender.renderer as _pr  # noqa: E402
from pyrender.constants import GLTF  # noqa: E402

from pointuv.errors import InputDataError
from pointuv.render.camera import Camera  # noqa: E402
from pointuv.render.gl_visibility import load_before_gl  # noqa: E402

MAX_FACES = (1 << 24) - 1
_renderers: dict[int, pyrender.OffscreenRenderer] = {}


@contextlib.contextmanager
def _single_sample() -> Iterator[None]:
    original = _pr.glRenderbufferStorageMultisample

    def storage(target, samples, internal_format, width, height):
        return original(target, 0, internal_format, width, height)

    _pr.glRenderbufferStorageMultisample = storage
    try:
        yield
    finally:
        _pr.glRenderbufferStorageMultisample = original


def _renderer(resolution: int) -> pyrender.OffscreenRenderer:
    """One renderer (GL context + framebuffers) per resolution, kept for the process."""
    if resolution not in _renderers:
        try:
            load_before_gl()
            _renderers[resolution] = pyrender.OffscreenRenderer(resolution, resolution)
        except Exception as e:  # platform errors come from several GL layers
            raise RuntimeError(
                f"pyrender could not open an offscreen GL context ({type(e).__name__}: {e}); "
                "set PYOPENGL_PLATFORM=egl (or osmesa) before starting Python"
            ) from None
    return _renderers[resolution]


def _gl_camera(camera: Camera) -> pyrender.PerspectiveCamera:
    # the mesh lies within sqrt(3)/2 of the origin
    znear = max(1e-3, camera.radius - 0.9) * 0.5
    return pyrender.PerspectiveCamera(
        yfov=np.radians(camera.fovy), aspectRatio=1.0, znear=znear, zfar=camera.radius + 1.0
    )


def _render(scene: pyrender.Scene, cameras: Sequence[Camera], resolution: int, flags: int) -> list[np.ndarray]:
    r = _renderer(resolution)
    cam_node = scene.add(_gl_camera(cameras[0]), pose=cameras[0].cam_to_world())
    out = []
    with _single_sample():
        for cam in cameras:
            scene.remove_node(cam_node)
            cam_node = scene.add(_gl_camera(cam), pose=cam.cam_to_world())
            color, _ = r.render(scene, flags=flags)
            out.append(np.asarray(color))
    return out


def face_ids(vertices: np.ndarray, faces: np.ndarray, cameras: Sequence[Camera], resolution: int) -> np.ndarray:
    """Triangle seen at each pixel centre, by rasterisation.

    Args:
        vertices: (V, 3) float, faces: (F, 3) int (F <= 2^24 - 1).
        cameras: the views; resolution: image side.

    Returns:
        (len(cameras), resolution * resolution) int64 face index, -1 for background; row-major,
        row 0 at the top (the order of `Camera.rays`).
    """
    faces = np.asarray(faces, np.int64)
    if len(faces) > MAX_FACES:
        raise InputDataError(f"pyrender backend encodes face ids in 24 bits; mesh has {len(faces)} faces")
    ids = np.arange(1, len(faces) + 1, dtype=np.int64)
    color = np.stack([(ids >> 16) & 255, (ids >> 8) & 255, ids & 255, np.full_like(ids, 255)], 1).astype(np.uint8)
    prim = pyrender.Primitive(
        positions=np.asarray(vertices, np.float32)[faces].reshape(-1, 3),
        color_0=np.repeat(color, 3, axis=0),
        mode=GLTF.TRIANGLES,
        material=pyrender.MetallicRoughnessMaterial(
            baseColorFactor=[1.0, 1.0, 1.0, 1.0], doubleSided=True, alphaMode="OPAQUE"
        ),
    )
    scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0, 0.0, 0.0])
    scene.add(pyrender.Mesh([prim]))
    images = _render(scene, cameras, resolution, pyrender.RenderFlags.FLAT)
    out = np.empty((len(cameras), resolution * resolution), np.int64)
    for i, c in enumerate(images):
        c = c.reshape(-1, c.shape[-1]).astype(np.int64)
        out[i] = ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]) - 1
    if out.max(initial=-1) >= len(faces):
        raise RuntimeError("pyrender returned an invalid face id: the framebuffer is not single-sample")
    return out


def render_textured(
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray,
    texture: np.ndarray,
    cameras: Sequence[Camera],
    resolution: int,
    background: float = 1.0,
) -> np.ndarray:
    """Draw the textured mesh directly with GL: unlit, linear filter, no mipmaps, no antialiasing.

    Args:
        vertices: (V, 3) float; faces: (F, 3) int; uv: (V, 2) float, v up (OBJ convention).
        texture: (R, R, 3) uint8, row 0 = top of the image.
        cameras, resolution: the views.
        background: grey level of empty pixels in [0, 1].

    Returns:
        (len(cameras), resolution, resolution, 3) uint8.
    """
    sampler = pyrender.Sampler(
        magFilter=GLTF.LINEAR, minFilter=GLTF.LINEAR, wrapS=GLTF.CLAMP_TO_EDGE, wrapT=GLTF.CLAMP_TO_EDGE
    )
    tex = pyrender.Texture(source=np.ascontiguousarray(texture, np.uint8), source_channels="RGB", sampler=sampler)
    material = pyrender.MetallicRoughnessMaterial(
        baseColorTexture=tex, baseColorFactor=[1.0, 1.0, 1.0, 1.0], doubleSided=True, alphaMode="OPAQUE"
    )
    prim = pyrender.Primitive(
        positions=np.asarray(vertices, np.float32),
        texcoord_0=np.asarray(uv, np.float32),
        indices=np.asarray(faces, np.uint32),
        mode=GLTF.TRIANGLES,
        material=material,
    )
    scene = pyrender.Scene(bg_color=[background] * 3 + [1.0], ambient_light=[0.0, 0.0, 0.0])
    scene.add(pyrender.Mesh([prim]))
    images = _render(scene, cameras, resolution, pyrender.RenderFlags.FLAT)
    return np.stack([c[..., :3] for c in images])
