"""The procedural toy set: deterministic per (seed, category, index), biased palette, solid
texture baked so that it survives the real preparation path."""

import json

import numpy as np
import pytest

from harness.cli.main import main
from pointuv.config import ToysetConfig
from pointuv.data.atlas import rasterize, texel_points, unwrap
from pointuv.data.mesh import load_mesh
from pointuv.data.shape import PreparedDataset
from pointuv.data.toyset import (
    PALETTE,
    RARE_COLORS,
    SCHEMES,
    Appearance,
    bake_texture,
    generate_toy,
    generate_toyset,
    random_appearance,
    solid_color,
    write_toy,
)
from pointuv.data.transfer import direct_transfer


def test_toys_are_a_pure_function_of_seed_category_index():
    a, b = generate_toy("chair", 3, seed=5), generate_toy("chair", 3, seed=5)
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    assert a.appearances == b.appearances and a.parts == b.parts
    c = generate_toy("chair", 4, seed=5)
    assert c.mesh.vertices.shape != a.mesh.vertices.shape or not np.allclose(c.mesh.vertices, a.mesh.vertices)
    for cat in ("chair", "table", "bench"):
        t = generate_toy(cat, 0, seed=0)
        ext = t.mesh.bounds[1] - t.mesh.bounds[0]
        assert t.mesh.bounds[0][1] >= -1e-9 and ext.max() > 0.3  # stands on the floor, sized like furniture


def test_file_contents_do_not_depend_on_the_category_order(tmp_path):
    m1 = generate_toyset(
        ToysetConfig(categories=["chair", "table"], shapes_per_category=2, texture_resolution=64),
        tmp_path / "a",
        progress=False,
    )
    m2 = generate_toyset(
        ToysetConfig(categories=["table", "chair"], shapes_per_category=2, texture_resolution=64),
        tmp_path / "b",
        progress=False,
    )
    assert {k: v["files"] for k, v in m1["shapes"].items()} == {k: v["files"] for k, v in m2["shapes"].items()}
    assert json.loads((tmp_path / "a" / "toyset.json").read_text())["shapes"].keys() == m1["shapes"].keys()


def test_palette_is_biased_to_white_wood_magenta():
    rng = np.random.default_rng(0)
    names = [random_appearance(rng).color_name for _ in range(400)]
    common = sum(n in ("white", "wood", "magenta") for n in names)
    assert _within_binomial(common, 400, 0.74) and common / 400 > 0.6 and set(names) <= set(PALETTE)
    assert len({random_appearance(rng).pattern for _ in range(200)}) == 5


def _within_binomial(count: int, n: int, p: float, z: float = 4.0) -> bool:
    return abs(count - n * p) <= z * np.sqrt(n * p * (1 - p)) + 1


def test_style_and_scheme_frequencies_follow_the_documented_tables():
    """Over 300 toys the style colour and the part scheme match PALETTE / SCHEMES (4 sigma)."""
    toys = [generate_toy(cat, i, seed=11) for cat in ("chair", "table", "bench") for i in range(100)]
    n = len(toys)
    for name, (_, p) in PALETTE.items():
        count = sum(t.style == name for t in toys)
        assert _within_binomial(count, n, p), (name, count / n, p)
    for name, p in SCHEMES.items():
        count = sum(t.scheme == name for t in toys)
        assert _within_binomial(count, n, p), (name, count / n, p)
    rare = sum(t.style in RARE_COLORS for t in toys) / n
    assert 0.06 < rare < 0.2  # rare styles exist, but are rare
    assert sum(PALETTE[c][1] for c in ("white", "wood", "magenta")) == pytest.approx(0.74)
    # the style is the surfaces' colour; every other group differs from it
    for t in toys[:100]:
        surf = {t.appearances[p["appearance"]].color_name for p in t.parts if p["group"] == "surface"}
        assert t.style in surf
        if t.scheme == "uniform":
            assert len(t.appearances) == 1
        if t.scheme == "two_tone":
            assert len(t.appearances) == 2 and t.appearances[0].color_name != t.appearances[1].color_name


def _chart_labels(mask: np.ndarray) -> tuple[np.ndarray, int]:
    from scipy import ndimage

    return ndimage.label(mask)


def test_a_part_keeps_its_colour_across_its_uv_charts():
    """Every part spans several charts; the base layer is one colour per part exactly, and the
    detailed texture's mean per (large) chart equals that colour: seams cut no colour."""
    toy = next(t for t in (generate_toy("chair", i, seed=0) for i in range(40)) if t.scheme == "per_part")
    res = 128
    atlas, base = bake_texture(toy, res, detail=False)
    _, full = bake_texture(toy, res)
    raster = rasterize(atlas.uv, atlas.faces, res)
    labels, n_charts = _chart_labels(raster.mask)
    chart_of_texel = labels[raster.texel[:, 0], raster.texel[:, 1]]
    part_of_texel = toy.face_part[raster.face]
    multi_chart_parts = 0
    for part in np.unique(part_of_texel):
        app = toy.appearances[toy.parts[part]["appearance"]]
        charts = np.unique(chart_of_texel[part_of_texel == part])
        multi_chart_parts += len(charts) > 1
        for c in charts:
            sel = chart_of_texel == c
            rows, cols = raster.texel[sel, 0], raster.texel[sel, 1]
            np.testing.assert_allclose(base[rows, cols], np.broadcast_to(app.color, (sel.sum(), 3)), atol=1e-6)
            if sel.sum() >= 400:  # enough texels to average many detail periods
                assert np.abs(full[rows, cols].mean(0) - np.asarray(app.color)).max() < 0.06, (part, c)
    assert multi_chart_parts >= 3 and n_charts > len(toy.parts)


def test_detail_has_energy_at_high_frequency():
    """Patterned appearances add texture at periods of a few texels of the toy atlas (R = 64);
    the base layer has none inside a chart."""
    from scipy import ndimage

    toy = generate_toy("table", 2, seed=0)
    stripes = Appearance("white", (0.9, 0.9, 0.9), "stripes", 10.0, (0.6, 0.0, 0.8), 0.8, (0.3, 0.3, 0.3), 0)
    toy.appearances[:] = [stripes] * len(toy.appearances)
    res = 64
    atlas, base = bake_texture(toy, res, detail=False)
    _, full = bake_texture(toy, res)
    mask = rasterize(atlas.uv, atlas.faces, res).mask
    interior = ndimage.binary_erosion(mask, iterations=3)

    def high_pass_rms(img):
        low = ndimage.uniform_filter(img, size=(7, 7, 1), mode="nearest")
        return float(np.sqrt(((img - low)[interior] ** 2).mean()))

    assert high_pass_rms(base) < 1e-6
    assert high_pass_rms(full) > 0.05
    # and the generated toys carry it: most appearances are patterned
    apps = [a for i in range(60) for a in generate_toy("chair", i, seed=3).appearances]
    assert np.mean([a.pattern != "plain" for a in apps]) > 0.8


def test_patterns_are_high_frequency():
    p = np.random.default_rng(1).uniform(-0.5, 0.5, (4000, 3))
    for pattern in ("wood_grain", "stripes", "checker", "noise"):
        a = Appearance("white", (0.9, 0.9, 0.9), pattern, 12.0, (0.0, 0.6, 0.8), 0.8, (0.3, 0.3, 0.3), 7)
        c = solid_color(p, a)
        assert c.std(axis=0).max() > 0.05, pattern
        assert c.min() >= 0 and c.max() <= 1


def test_plain_toy_survives_preparation_exactly(tmp_path):
    # a single-colour solid texture must come out of bake -> OBJ -> prepare with no seam bleeding
    toy = generate_toy("table", 1, seed=0)
    plain = Appearance("magenta", (0.78, 0.12, 0.58), "plain", 1.0, (1.0, 0.0, 0.0), 0.0, (0, 0, 0), 0)
    toy.appearances[:] = [plain] * len(toy.appearances)
    write_toy(toy, tmp_path, texture_resolution=64)
    source = load_mesh(tmp_path / "table" / "table_001.obj")
    atlas = unwrap(source.vertices, source.faces, 48, 2)
    colors = direct_transfer(source, rasterize(atlas.uv, atlas.faces, 48))
    assert np.abs(colors - np.float32([0.78, 0.12, 0.58])).max() <= 0.5 / 255 + 1e-6


def test_patterned_toy_transfer_follows_the_solid_texture(tmp_path):
    toy = generate_toy("chair", 2, seed=0)
    noise = Appearance("wood", (0.6, 0.4, 0.22), "noise", 3.0, (1.0, 0.0, 0.0), 0.8, (0.2, 0.1, 0.05), 3)
    toy.appearances[:] = [noise] * len(toy.appearances)
    write_toy(toy, tmp_path, texture_resolution=256)
    source = load_mesh(tmp_path / "chair" / "chair_002.obj")
    atlas = unwrap(source.vertices, source.faces, 64, 2)
    raster = rasterize(atlas.uv, atlas.faces, 64)
    # back to the toy's own frame: normalised = (raw - center) * scale
    pts = texel_points(atlas, raster) / source.scale + source.center
    err = np.abs(direct_transfer(source, raster) - solid_color(pts, noise)).max(1)
    # smooth noise baked at 256 and read back bilinearly: small everywhere
    assert np.median(err) < 0.01 and err.max() < 0.06, (np.median(err), err.max())


def test_toyset_cli_generates_and_prepares(tmp_path, capsys):
    code = main(
        [
            "toyset",
            "--out",
            str(tmp_path / "m"),
            "--prepare-out",
            str(tmp_path / "p"),
            "--set",
            "toyset.shapes_per_category=2",
            "--set",
            "toyset.texture_resolution=64",
            "--set",
            "data.resolution=64",
            "--set",
            "data.num_points=32",
            "--set",
            "data.style_clusters=2",
            "--workers",
            "1",
        ]
    )
    out = capsys.readouterr().out
    assert code == 0, out
    ds = PreparedDataset(tmp_path / "p")
    assert ds.ids() == ["chair/chair_000", "chair/chair_001", "table/table_000", "table/table_001"]
    assert {ds[i].category for i in ds.ids()} == {"chair", "table"}
    assert "prepared 4 (4 computed" in out
    manifest = json.loads((tmp_path / "m" / "toyset.json").read_text())
    assert sorted(manifest["shapes"]) == ds.ids()
