"""`pointuv evaluate --meshes`: matching by id, the geometry check, rendering a mesh's own
appearance, and the command's report of every skip (meshes written by the tests)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import trimesh

from eval.meshes import (
    DEFAULT_TOLERANCE,
    FLOOR_NAME,
    evaluate_meshes,
    geometry_difference,
    match_meshes,
    mesh_diagnostics_of,
    mesh_in_atlas,
    mesh_vertices,
    render_mesh,
)
from eval.protocol import get_protocol
from eval.renders import EvalInputError, real_texture, render_views
from eval.schema import load_metrics
from harness.cli.main import main
from harness.paired import kept_rows
from pointuv.data.mesh import load_mesh
from pointuv.data.transfer import bilinear_sample
from tests.shape_fixtures import tiny_toyset

PROTOCOL = dict(views=2, resolution=64)


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """4 test shapes (2 chairs, 2 tables) at R = 32."""
    ds, _ = tiny_toyset(tmp_path_factory.mktemp("mesh_eval"), test_fraction=0.67)
    assert len(ds.ids("test")) == 4, ds.ids("test")
    return ds


def _own_uv_mesh(ds, sid, dest):
    """The prepared viewer copy (model.obj + mtl + texture.png): its own UVs, in its own folder."""
    dest.mkdir(parents=True, exist_ok=True)
    for f in ("model.obj", "model.mtl", "texture.png"):
        shutil.copy(ds.root / sid / f, dest / f)
    return dest / "model.obj"


def _vertex_colour_ply(shape, path, displace: float = 0.0):
    """The atlas mesh with the GT colour at each vertex's uv; `displace` pushes the upper half outwards."""
    v = shape.vertices.astype(np.float64).copy()
    if displace:
        up = v[:, 1] > np.median(v[:, 1])
        v[up, 0] += displace * np.sign(v[up, 0])
    rgb = bilinear_sample(shape.texture, shape.uv.astype(np.float64))
    colours = np.concatenate([np.round(rgb * 255), np.full((len(v), 1), 255)], 1).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(v, shape.faces, vertex_colors=colours, process=False).export(path)
    return path


def test_matching_rule_stem_or_folder_and_ambiguity(tmp_path):
    ids = ["chair/a", "chair/b", "table/c"]
    for rel in ("x/chair/a.obj", "chair/b/mesh.ply", "extra/other.obj"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("")
    m = match_meshes(tmp_path, ids)
    assert {k: v.relative_to(tmp_path).as_posix() for k, v in m.files.items()} == {
        "chair/a": "x/chair/a.obj",
        "chair/b": "chair/b/mesh.ply",
    }
    assert [p.name for p in m.unmatched] == ["other.obj"] and m.missing == ["table/c"]
    (tmp_path / "chair" / "a").mkdir()
    (tmp_path / "chair" / "a" / "again.glb").write_text("")
    with pytest.raises(EvalInputError, match=r"test shape chair/a is matched by 2 files"):
        match_meshes(tmp_path, ids)


def test_own_uv_mesh_renders_as_the_prepared_gt(prepared):
    """The prepared shape's own-UV copy, rendered from its file, gives the GT render (to PNG
    rounding of the texture and edge pixels)."""
    protocol = get_protocol(**PROTOCOL)
    sid = prepared.ids("test")[0]
    shape = prepared[sid]
    mesh = load_mesh(prepared.root / sid / "model.obj")
    verts = mesh_vertices(mesh, prepared.normalisation)
    chamfer, hausdorff = geometry_difference(verts, mesh.faces, shape)
    assert chamfer < DEFAULT_TOLERANCE / 2 and hausdorff < 0.05, (chamfer, hausdorff)
    got = render_mesh(mesh, verts, protocol.cameras(sid, "fake", 0), protocol)
    want = render_views(shape, real_texture(shape, protocol)[None], protocol, role="fake")[0]
    close = ((got - want).abs().amax(1) < 2.5 / 255).float().mean()
    assert close > 0.97, float(close)


def test_own_uv_mesh_carried_into_the_atlas_is_the_gt(prepared):
    """The own-UV copy carried back into the test shape's atlas reads the GT's colours (to the
    PNG rounding of its texture and the bilinear read): its diagnostics against the GT sit near 0,
    far below a blurred copy's; the texture is the same bytes on a second call."""
    from scipy.ndimage import gaussian_filter

    sid = prepared.ids("test")[0]
    shape = prepared[sid]
    mesh = load_mesh(prepared.root / sid / "model.obj")
    verts = mesh_vertices(mesh, prepared.normalisation)
    tex = mesh_in_atlas(mesh, verts, shape)
    assert np.array_equal(tex, mesh_in_atlas(mesh, verts, shape))
    mask = np.zeros(tex.shape[1:], bool)
    from pointuv.data.atlas import rasterize

    r = rasterize(shape.uv, shape.faces, shape.resolution)
    mask[r.texel[:, 0], r.texel[:, 1]] = True
    err = np.abs(tex.transpose(1, 2, 0)[mask] - shape.texture[mask])
    # a texel read a twentieth of a texel off its centre, and at R = 32 with a 1-texel gutter a few
    # edge texels read the neighbouring chart's border (the floor row's share of the diagnostics)
    assert np.median(err) < 4 / 255 and np.quantile(err, 0.9) < 0.05, (np.median(err), np.quantile(err, 0.9))
    own = mesh_diagnostics_of(mesh, verts, shape, seam_jump=0.01)
    assert own["values"]["seam_jump"] == 0.01 and own["gt"]["seam_jump"] is not None
    blurred = gaussian_filter(shape.texture, (1.5, 1.5, 0))
    from eval.diagnostics import mesh_diagnostics

    blur = mesh_diagnostics(shape, [blurred.transpose(2, 0, 1)]).values
    faded = 0.7 * shape.texture + 0.3 * shape.texture.reshape(-1, 3).mean(0)
    fade = mesh_diagnostics(shape, [faded.transpose(2, 0, 1)]).values
    # what the transfer itself adds (this path's floor) is well under what a blur or a fade does
    assert own["values"]["gt_detail"] < 0.5 * blur["gt_detail"], (own["values"], blur)
    assert own["values"]["gt_colour"] < 0.5 * fade["gt_colour"], (own["values"], fade)


def test_displaced_mesh_is_measured_far(prepared):
    shape = prepared[prepared.ids("test")[1]]
    near = geometry_difference(shape.vertices, shape.faces, shape)[0]
    v = shape.vertices.astype(np.float64).copy()
    v[v[:, 1] > np.median(v[:, 1]), 0] *= 1.5
    far = geometry_difference(v, shape.faces, shape)[0]
    assert near < DEFAULT_TOLERANCE / 2 and far > DEFAULT_TOLERANCE, (near, far)


def test_evaluate_meshes_command(prepared, tmp_path):
    a, b, c, d = prepared.ids("test")
    meshes = tmp_path / "meshes"
    _own_uv_mesh(prepared, a, meshes / a)
    _vertex_colour_ply(prepared[b], meshes / f"{b}.ply")
    _vertex_colour_ply(prepared[c], meshes / f"{c}.ply", displace=0.3)
    (meshes / "notes").mkdir()
    shutil.copy(prepared.root / a / "model.obj", meshes / "notes" / "unrelated.obj")
    out = tmp_path / "result.json"
    sets = sum((["--set", f"eval.{k}={v}"] for k, v in PROTOCOL.items()), [])
    args = [
        "evaluate",
        "--data",
        str(prepared.root),
        "--meshes",
        str(meshes),
        "--no-cache",
        "--bootstrap",
        "0",
        "--quiet",
        *sets,
    ]
    assert main([*args, "--json", str(out)]) == 0
    m = load_metrics(out)  # the metrics file compare / regress read
    res = m.evaluation
    assert sorted(res["meshes"]) == [a, b] and res["missing"] == [d]
    assert (res["scored"], res["test_shapes"]) == (2, 4)
    fk = m.methods["meshes"].categories
    assert sum(c.n_meshes for k, c in fk.items() if k != "all") == 2 and m.protocol.name.startswith("pointuv-v1")
    why = res["skipped"][str(meshes / f"{c}.ply")]
    assert (
        why.startswith(f"geometry differs from test shape {c}: Chamfer") and f"tolerance {DEFAULT_TOLERANCE:g}" in why
    )
    assert float(why.split("Chamfer ")[1].split(",")[0]) > DEFAULT_TOLERANCE
    assert res["skipped"][str(meshes / "notes" / "unrelated.obj")] == "matches no test shape id"
    top = "all" if "all" in fk else next(iter(fk))
    assert np.isfinite(fk[top].fid.value) and fk[top].fid.value >= 0
    # the floor: the test shapes' own source meshes (the toy OBJs the manifest names) on the same shapes
    floor = m.methods[FLOOR_NAME]
    assert floor.role == "reference" and res["floor"]["meshes"].keys() == res["meshes"].keys()
    assert {k: v["file"] for k, v in res["floor"]["meshes"].items()} == {
        i: prepared.manifest[i]["source"] for i in (a, b)
    }
    # the kept rows reproduce the recorded numbers (compare's check), for both sets
    for name in ("meshes", FLOOR_NAME):
        assert kept_rows(out, m, name) is not None
    # --strict: 2 of 4 test shapes scored is a failure for CI
    assert main([*args, "--strict", "--no-floor", "--json", str(tmp_path / "strict.json")]) == 1
    assert FLOOR_NAME not in load_metrics(tmp_path / "strict.json").methods
    # seam jump (its values: tests/eval/test_diagnostics.py): a number for the own-UV mesh, "not
    # defined" (null) for vertex colours, which have no seams
    assert 0 <= res["meshes"][a]["seam_jump"] <= 3**0.5 and res["meshes"][b]["seam_jump"] is None


def test_too_few_usable_meshes_lists_the_skips(prepared, tmp_path):
    a, b = prepared.ids("test")[:2]
    _own_uv_mesh(prepared, a, tmp_path / a)
    _vertex_colour_ply(prepared[b], tmp_path / f"{b}.ply", displace=0.3)
    with pytest.raises(EvalInputError, match=r"1 usable mesh\(es\).*geometry differs from test shape .*without a mesh"):
        evaluate_meshes(
            prepared.shapes("test"), tmp_path, get_protocol(**PROTOCOL), prepared.normalisation, bootstrap=0
        )
