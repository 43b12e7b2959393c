"""Evaluation benchmark: seconds per mesh for the protocol's renders + Inception features.

Ours (G-buffer + deferred lookup, in memory) against the naive path (pyrender draws each
textured OBJ, the renders go to PNG and are read back), both ending in the same clean resize
and the same Inception forward, measured side by side in one run on generated meshes
(deformed icospheres sharing one xatlas atlas; nothing from the project's data). Reported:
the split into G-buffer / lookup / resize / Inception (the default G-buffer, rasterised with only
the undecided pixels ray-cast, beside casting every pixel's ray and the rasteriser alone), the
whole against the Inception forward alone on the same images, the whole
`eval.api.fake_features` call with G-buffers cached (what evaluating another method's textures
costs once the real set has been evaluated), and the diagnostics of the same texture
(`eval.diagnostics`: seam jump, part colour, detail energy, style; precision / recall / density /
coverage; the SWD of the renders' patches, read back from PNG as the bench does; docs/diagnostics.md) against
the Inception forward on its renders (limit: 20 %). The meshes get a `toy.json` that cuts them
into four parts by octant of x and z, so the toy diagnostics run as on a toy shape.

    .venv/bin/python benchmarks/eval.py                       # 3 meshes, 20k faces, 512 px, 4 views
    .venv/bin/python benchmarks/eval.py --meshes 2 --subdivisions 4

Every path ends in the same Inception forward on the same images, so its fastest call is "the
Inception forward alone" and a path's whole is the sum of its stages (each the fastest of
`--repeats` runs, interleaved so that load drifts hit every stage). Timings are wall-clock
medians over meshes; on a shared machine they move with its load, the ratios much less.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import trimesh  # noqa: E402
import xatlas  # noqa: E402

from eval.api import ViewLookup, fake_features  # noqa: E402
from eval.diagnostics import mesh_diagnostics, mesh_geometry  # noqa: E402
from eval.features import InceptionFeatures  # noqa: E402
from eval.prdc import prdc  # noqa: E402
from eval.protocol import get_protocol  # noqa: E402
from eval.resize import resize_clean  # noqa: E402
from eval.swd import SlicedProjector, png_descriptors, sign_flip_swd  # noqa: E402
from pointuv.data.shape import PreparedShape  # noqa: E402
from pointuv.data.textured_mesh import write_textured_mesh  # noqa: E402
from pointuv.io import load_rgb, save_png  # noqa: E402
from pointuv.render import gl_visibility, pyrender_backend  # noqa: E402
from pointuv.render.gbuffer import compute_gbuffer, pixel_hits, sparse_gbuffer  # noqa: E402


def make_meshes(n: int, subdivisions: int, tex_res: int, seed: int = 0) -> list[PreparedShape]:
    """n deformed icospheres in one xatlas atlas, each with a procedural texture."""
    base = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.45)
    vmap, faces, uv = xatlas.parametrize(base.vertices, base.faces)
    v0 = base.vertices[vmap]
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:tex_res, 0:tex_res] / tex_res
    out = []
    for i in range(n):
        scale = rng.uniform(0.7, 1.1, 3)
        bump = 1.0 + 0.08 * np.sin(rng.uniform(3, 9) * v0[:, :1] + rng.uniform(0, 6)) * np.cos(4 * v0[:, 1:2])
        v = (v0 * bump * scale).astype(np.float32)
        f = rng.uniform(4, 40, 3)
        tex = np.stack(
            [0.5 + 0.5 * np.sin(f[0] * xx + i), 0.5 + 0.5 * np.cos(f[1] * yy), 0.5 + 0.5 * np.sin(f[2] * (xx + yy))], -1
        ).astype(np.float32)
        tex = np.round(tex * 255) / 255  # a PNG texture's values
        z = np.zeros((4, 3), np.float32)
        out.append(
            PreparedShape(
                shape_id=f"bench/{i}",
                coord=np.zeros((1, 1, 3), np.float32),
                normal=np.zeros((1, 1, 3), np.float32),
                mask=np.ones((tex_res, tex_res), bool),
                texture=tex,
                points=z,
                point_normals=z,
                point_colors=z,
                point_texels=np.zeros((4, 2), np.int64),
                vertices=v,
                faces=faces.astype(np.int64),
                uv=uv.astype(np.float32),
            )
        )
    return out


def write_obj(shape: PreparedShape, folder: Path) -> Path:
    """The shape as the OBJ + MTL + PNG a method would hand in (`pointuv.data.textured_mesh`)."""
    return write_textured_mesh(
        folder / shape.shape_id.replace("/", "_"), shape.vertices, shape.faces, shape.uv, shape.texture, glb=False
    )[0]


class Clock:
    """Wall-clock per (stage, mesh): the minimum over repeats (robust to a loaded machine), then
    the median over meshes."""

    def __init__(self):
        self.t: dict[str, dict[int, list[float]]] = {}
        self.mesh = 0

    def __call__(self, name: str, fn, *args, **kw):
        t0 = time.perf_counter()
        out = fn(*args, **kw)
        self.t.setdefault(name, {}).setdefault(self.mesh, []).append(time.perf_counter() - t0)
        return out

    def count(self, name: str, value: float) -> None:
        """Record a number (not a time) for the current mesh."""
        self.t.setdefault(name, {}).setdefault(self.mesh, []).append(value)

    def med(self, name: str) -> float:
        if name not in self.t:
            return float("nan")
        return float(np.median([min(v) for v in self.t[name].values()]))


def ours(shape, protocol, net, clock: Clock, cache_dir: Path):
    """What `eval.api` does per render set: sparse G-buffer -> 8-bit lookup -> resize -> Inception."""
    cams = protocol.cameras(shape.shape_id, "fake")
    args = (shape.vertices, shape.faces, shape.uv, cams, protocol.resolution)
    for p in cache_dir.rglob("*.npz"):
        p.unlink()  # cold G-buffer every run
    clock("ours.gbuffer_cold", sparse_gbuffer, *args, protocol.gbuffer_backend, cache_dir=cache_dir)
    views = clock("ours.gbuffer_cached", sparse_gbuffer, *args, protocol.gbuffer_backend, cache_dir=cache_dir)
    other = "pyrender" if protocol.gbuffer_backend == "raycast" else "raycast"
    clock(f"gbuffer_cold.{other}", sparse_gbuffer, *args, other)
    clock("gbuffer_cold.cast_all", sparse_gbuffer, *args, "raycast", rasterize=False)  # every pixel's ray
    clock.count("cast", sum(h.cast for h in pixel_hits(*args[:2], cams, protocol.resolution, "raycast")))
    lookup = clock("ours.grid", ViewLookup, views, protocol.resolution)
    img = clock("ours.lookup", lookup.render_uint8, shape.texture_tensor(), protocol.background)
    resized = clock("ours.resize", resize_clean, img)
    clock("inception", net.from_resized, resized)
    return resized, img


def naive(shape, obj: Path, protocol, net, clock: Clock, folder: Path):
    cams = protocol.cameras(shape.shape_id, "fake")

    def load():
        m = trimesh.load(obj, process=False, force="mesh")
        return m, np.asarray(m.visual.material.image.convert("RGB"))

    m, tex = clock("naive.load_obj", load)
    imgs = clock(
        "naive.gl_render",
        pyrender_backend.render_textured,
        m.vertices,
        m.faces,
        m.visual.uv,
        tex,
        cams,
        protocol.resolution,
    )

    def png_round_trip():
        paths = [save_png(folder / f"{shape.shape_id.replace('/', '_')}_{v}.png", im) for v, im in enumerate(imgs)]
        return np.stack([load_rgb(p)[0] for p in paths])

    back = clock("naive.png_write_read", png_round_trip)
    resized = clock("naive.resize", resize_clean, back)
    clock("inception", net.from_resized, resized)


def with_toy_parts(shape: PreparedShape, folder: Path) -> PreparedShape:
    """`shape` with a `toy.json` in `folder`: four patterned parts by the sign of x and z."""
    import dataclasses

    from pointuv.data.toy_parts import TOY_PARTS_FILE, ToyParts
    from pointuv.io import atomic_write_json

    c = shape.vertices[shape.faces].mean(1)
    face_part = (c[:, 0] > 0).astype(np.int64) + 2 * (c[:, 2] > 0)
    parts = [
        {
            "name": f"part{i}",
            "group": "surface" if i == 0 else "frame",
            "appearance": i,
            "color": "white",
            "pattern": "noise",
        }
        for i in range(4)
    ]
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_json(folder / TOY_PARTS_FILE, ToyParts("white", "per_part", parts, face_part).to_json())
    return dataclasses.replace(shape, root=folder)


def diagnostics(shape, clock: Clock) -> None:
    """A mesh's diagnostics: its atlas geometry (once per mesh, shared by every set), then one texture."""
    g = clock("diagnostics.geometry", mesh_geometry, shape)
    clock("diagnostics.texture", mesh_diagnostics, shape, [shape.texture_tensor()], g)


def swd_descriptors(shape, img: torch.Tensor, clock: Clock, folder: Path, background: float) -> list:
    """The mesh's SWD patches as the bench reads them: from its renders' PNG files (written once,
    outside the clock; decoding is timed)."""
    paths = [folder / f"view{v}.png" for v in range(len(img))]
    for p, x in zip(paths, img):
        save_png(p, x.permute(1, 2, 0).numpy())
    return clock("swd.descriptors", png_descriptors, paths, shape.shape_id, background=background)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--meshes", type=int, default=3)
    ap.add_argument("--subdivisions", type=int, default=5, help="icosphere subdivisions (5 = 20480 faces)")
    ap.add_argument("--texture", type=int, default=512, help="atlas resolution")
    ap.add_argument("--resolution", type=int, default=512)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--backend", choices=("raycast", "pyrender"), default="raycast")
    ap.add_argument("--repeats", type=int, default=3, help="runs per mesh; the fastest counts")
    args = ap.parse_args(argv)

    protocol = get_protocol(resolution=args.resolution, views=args.views, gbuffer_backend=args.backend)
    t0 = time.perf_counter()
    shapes = make_meshes(args.meshes, args.subdivisions, args.texture)
    print(
        f"{len(shapes)} meshes of {len(shapes[0].faces)} faces, atlas {args.texture}^2 "
        f"(xatlas {time.perf_counter() - t0:.1f} s); protocol {protocol}; torch threads {torch.get_num_threads()}, "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    net = InceptionFeatures(protocol, batch_size=args.views)
    net.from_resized(torch.full((1, 3, 299, 299), 128.0))  # warm-up: TorchScript profiles its first calls
    t0 = time.perf_counter()
    try:
        gl_visibility.context()  # once per process: EGL context + shaders
        print(f"GL context and shaders (once per process): {time.perf_counter() - t0:.3f} s")
    except gl_visibility.GLUnavailable as e:
        print(f"no GL context ({e}): the default G-buffer casts every pixel")
    clock = Clock()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        objs = [write_obj(s, tmp / "objs") for s in shapes]
        shapes = [with_toy_parts(s, tmp / "toy" / str(i)) for i, s in enumerate(shapes)]
        (tmp / "cache").mkdir()
        feats: dict[int, np.ndarray] = {}
        swd_descs: dict[int, list] = {}
        for _ in range(args.repeats):  # repeats outermost: load drifts hit every stage
            for i, (s, obj) in enumerate(zip(shapes, objs)):
                clock.mesh = i
                resized, img = ours(s, protocol, net, clock, tmp / "cache")
                naive(s, obj, protocol, net, clock, tmp / "png")
                feats[i] = np.asarray(clock("inception", net.from_resized, resized), np.float64)
                diagnostics(s, clock)
                swd_descs[i] = swd_descriptors(s, img, clock, tmp / "swd" / str(i), protocol.background)

        # precision / recall / density / coverage of the meshes' rows against themselves plus noise
        rows = np.concatenate([feats[i] for i in sorted(feats)])
        other = rows + np.random.default_rng(0).normal(0, rows.std(), rows.shape)
        clock.mesh = 0
        for _ in range(args.repeats):
            clock("prdc", prdc, rows, other)
        # SWD of a set against the real set: one projection and one sort of the set's pooled
        # projections (the real set's are shared by every set of a run) and the distance; the
        # paired test beside it
        real_d = {str(i): d for i, d in swd_descs.items()}
        fake_d = {str(i): [x[::-1].copy() for x in d] for i, d in swd_descs.items()}
        proj = SlicedProjector(real_d)
        real_sorted = proj.pooled(real_d)

        def swd_set():
            return proj.distance(real_sorted, proj.pooled(fake_d))

        for _ in range(args.repeats):
            clock("swd.set", swd_set)
            clock("swd.test", sign_flip_swd, real_d, fake_d, real_d, n_perm=1000)
        # the API end to end with G-buffers cached and new textures (features are not cached)
        api_cache = tmp / "api"
        g = torch.Generator().manual_seed(1)
        first = {(s.shape_id, 0): torch.rand(3, args.texture, args.texture, generator=g) for s in shapes}
        fake_features(shapes, first, protocol, cache_dir=api_cache, progress=False)
        api_s = []
        for _ in range(args.repeats):
            new = {(s.shape_id, 0): torch.rand(3, args.texture, args.texture, generator=g) for s in shapes}
            t = time.perf_counter()
            fake_features(shapes, new, protocol, cache_dir=api_cache, progress=False)
            api_s.append((time.perf_counter() - t) / len(shapes))
        api_s = min(api_s)

        s = shapes[0]
        cams = get_protocol(views=4).cameras(s.shape_id)
        clock.mesh = 0
        for _ in range(args.repeats):
            loss_gb = {
                b: clock(f"gbuffer1024.{b}", compute_gbuffer, s.vertices, s.faces, s.uv, cams, 1024, b)
                for b in ("raycast", "pyrender")
            }
            clock("gbuffer1024.cast_all", compute_gbuffer, s.vertices, s.faces, s.uv, cams, 1024, rasterize=False)
            clock(
                "gl1024",
                pyrender_backend.render_textured,
                s.vertices,
                s.faces,
                s.uv,
                np.round(s.texture * 255).astype(np.uint8),
                cams,
                1024,
            )

    m = clock.med
    inc = m("inception")  # the same forward on the same images in all three paths: fastest call
    other = "pyrender" if protocol.gbuffer_backend == "raycast" else "raycast"
    nan = float("nan")
    rows = [
        (f"G-buffer cold ({protocol.gbuffer_backend}) / GL render", m("ours.gbuffer_cold"), m("naive.gl_render")),
        (f"G-buffer cold ({other})", m(f"gbuffer_cold.{other}"), nan),
        ("G-buffer cold (raycast, every pixel cast)", m("gbuffer_cold.cast_all"), nan),
        ("G-buffer cached (read)", m("ours.gbuffer_cached"), nan),
        ("load OBJ + texture", nan, m("naive.load_obj")),
        ("lookup grid (once per mesh + views)", m("ours.grid"), nan),
        ("texture lookup + 8-bit", m("ours.lookup"), nan),
        ("PNG write + read", nan, m("naive.png_write_read")),
        ("clean resize", m("ours.resize"), m("naive.resize")),
        ("Inception", inc, inc),
    ]
    cold = m("ours.gbuffer_cold") + m("ours.grid") + m("ours.lookup") + m("ours.resize") + inc
    rest = m("ours.grid") + m("ours.lookup") + m("ours.resize") + inc
    cast_all = m("gbuffer_cold.cast_all") + rest
    warm = m("ours.gbuffer_cached") + m("ours.grid") + m("ours.lookup") + m("ours.resize") + inc
    nv = sum(m(k) for k in ("naive.load_obj", "naive.gl_render", "naive.png_write_read", "naive.resize")) + inc
    f = lambda x: "-" if np.isnan(x) else f"{x:8.3f}"  # noqa: E731
    print(
        f"\nseconds per mesh ({args.views} views at {args.resolution}^2): fastest of {args.repeats} runs, "
        f"median over {len(shapes)} meshes"
    )
    print(f"{'stage':40s} {'ours':>10s} {'naive':>10s}")
    for name, a, b in rows:
        print(f"{name:40s} {f(a):>10s} {f(b):>10s}")
    print(f"{'total (cold G-buffer)':40s} {f(cold):>10s} {f(nv):>10s}")
    print(f"{'total (cached G-buffer)':40s} {f(warm):>10s}")
    print(
        f"\nwhole / Inception alone (stage sums): ours cold {cold / inc:.3f}x (target: within 1.2x), "
        f"ours cached {warm / inc:.3f}x, naive {nv / inc:.3f}x; ours cold casting every pixel {cast_all / inc:.3f}x"
    )
    gl = m("naive.gl_render")
    print(
        f"G-buffer cold / GL render of the same views: {protocol.gbuffer_backend} {m('ours.gbuffer_cold') / gl:.2f}x, "
        f"{other} {m(f'gbuffer_cold.{other}') / gl:.2f}x, every pixel cast {m('gbuffer_cold.cast_all') / gl:.2f}x; "
        f"pixels ray-cast by the default: {m('cast'):.0f} of {args.views * args.resolution**2} per mesh"
    )
    print(
        f"eval.api.fake_features per mesh, G-buffers cached: {api_s:.3f} s = {api_s / inc:.3f}x Inception alone "
        "(target: within 1.1x)"
    )
    dg, dt, pr = m("diagnostics.geometry"), m("diagnostics.texture"), m("prdc") / len(shapes)
    sd, ss, st = m("swd.descriptors"), m("swd.set") / len(shapes), m("swd.test") / len(shapes)
    print(
        f"diagnostics per mesh (same texture, same run): atlas geometry {dg:.4f} s (once per mesh), per texture "
        f"{dt:.4f} s, precision / recall / density / coverage {pr:.4f} s, SWD patches from the PNGs {sd:.4f} s "
        f"+ distance {ss:.4f} s (its paired test, 1000 patterns: {st:.4f} s); "
        f"one set {(dg + dt + pr + sd + ss) / inc:.3f}x Inception "
        f"on its {args.views} views, each further set {(dt + pr + sd + ss) / inc:.3f}x (limit 0.2x)"
    )
    ra, py, ca, gl = (m(k) for k in ("gbuffer1024.raycast", "gbuffer1024.pyrender", "gbuffer1024.cast_all", "gl1024"))
    agree = (loss_gb["raycast"].face_id == loss_gb["pyrender"].face_id).float().mean().item()
    print(
        f"G-buffer at 1024^2, 4 views (rendering-loss size): raycast {ra:.3f} s, every pixel cast {ca:.3f} s, "
        f"pyrender {py:.3f} s, GL render {gl:.3f} s (raycast / every pixel cast {ra / ca:.2f}x, / GL render "
        f"{ra / gl:.2f}x; pyrender on the same triangle on {100 * agree:.3f}% of pixels)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
