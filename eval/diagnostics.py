"""Per-mesh diagnostics of a texture set, beside FID / KID / LPIPS (docs/diagnostics.md).

One mesh's diagnostics are a function of its prepared shape and its textures only, so a set is
measured shard by shard (any process count gives the same values) and the paired tests over
meshes (`eval.bootstrap.sign_flip_mean`) apply to each unchanged:

    seam_jump       colour jump across UV seams (`eval.seams`); any mesh; lower is better, read by
                    the gate above the GT's own seam jump (recorded beside it, `gt_per_shape`)
    gt_detail       two-sided band-pass energy error against the mesh's own GT, every covered
                    texel (`eval.gt_diagnostics`); any mesh; lower is better (GT 0)
    gt_colour       sliced Wasserstein distance of the covered texels' CIELAB colours to the
                    GT's (`eval.gt_diagnostics`); any mesh; lower is better (GT 0)
    part_colour     per-chart spread of each part's colour (`eval.toy_diagnostics`); toy; lower
    detail_energy   high-frequency energy over the GT's on the patterned parts; toy; nearer 1
                    is better (the gate reads |ln ratio|: blur and noise both worse)
    style_match     share of samples whose main surface is in the GT's colour family; toy; higher

A mesh's value is the mean over its samples; None ("not defined": a mesh without seams, a toy
diagnostic on a shape without `toy.json`, no part with two charts, a GT without detail) is kept
as None and never averaged in. The main surface's colour family of every sample is kept too,
for the set's style coverage (`eval.toy_diagnostics.style_coverage`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from eval.gt_diagnostics import RATIO_CLIP, GtReference, TexelStencils
from eval.schema import DIAGNOSTIC_BETTER, PRDC_BETTER, SET_METRIC_BETTER, Diagnostic
from eval.seams import SeamTexels, atlas_seam_jump, face_charts, seam_texels
from eval.toy_diagnostics import ToyLayout, detail_energy, detail_energy_ratio, main_surface_family, part_colour_spread
from pointuv.data.atlas import rasterize
from pointuv.data.shape import PreparedShape
from pointuv.data.toy_parts import load_toy_parts

# name -> which direction is better (defined with the schema, eval.schema.BETTER); the gate flags the other one
DIAGNOSTICS = DIAGNOSTIC_BETTER
TOY_DIAGNOSTICS = ("part_colour", "detail_energy", "style_match")
# diagnostics defined on any mesh with a GT texture (no toy.json needed)
GT_DIAGNOSTICS = ("seam_jump", "gt_detail", "gt_colour")
# diagnostics whose GT value is recorded beside them (`eval.schema.Diagnostic.gt_per_shape`)
GT_REFERENCE = ("seam_jump",)
# set-level diagnostics: of the Inception features (`eval.prdc`, all higher-is-better) and the
# renders' patch distribution (`eval.swd`, lower is better)
SET_METRICS = SET_METRIC_BETTER
PRDC_METRICS = PRDC_BETTER
LABELS = {
    "seam_jump": "seam jump",
    "gt_detail": "detail vs GT",
    "gt_colour": "colour vs GT",
    "part_colour": "part colour",
    "detail_energy": "detail energy",
    "style_match": "style match",
    "swd": "SWD",
    "precision": "precision",
    "recall": "recall",
    "density": "density",
    "coverage": "coverage",
}
EXPLAIN = {
    "seam_jump": (
        "mean RGB distance between the two sides of every UV seam at the same surface point (GT ~0; lower is better)"
    ),
    "gt_detail": (
        "mean over 2 bands (1, 2 texels) of |ln| of the band-pass energy over the GT's, every covered texel "
        "(GT 0; blur and noise both raise it; lower is better)"
    ),
    "gt_colour": (
        "sliced Wasserstein distance of the covered texels' CIELAB colours to the GT's, 64 fixed directions "
        "(GT 0; fades, hue shifts, grey-scale raise it; lower is better)"
    ),
    "part_colour": (
        "mean distance of each part's per-chart mean colour from the part's mean, toy set (GT ~0; lower is better)"
    ),
    "detail_energy": (
        "high-frequency (Laplacian) energy of the patterned parts over the GT's, toy set (GT 1; blur lowers it, "
        "noise raises it; nearer 1 is better, the gate reads |ln ratio|)"
    ),
    "style_match": "share of samples whose main surface is in the GT's colour family, toy set (GT 1; higher is better)",
    "swd": "sliced Wasserstein distance between the 7 x 7 Laplacian-pyramid patches of the generated and real "
    "renders, mean over levels (Karras et al. 2018; lower is better; sees blur, flat colour and seams)",
    "precision": "share of generated renders inside the k = 3 nearest-neighbour ball of some real render, Inception "
    "features (Kynkaanniemi et al. 2019; low = bad samples)",
    "recall": "share of real renders inside the k = 3 ball of some generated render (low = collapsed)",
    "density": "real k = 5 balls holding a generated render, on average, over k (Naeem et al. 2020; 1 for the same "
    "distribution)",
    "coverage": "share of real renders whose k = 5 ball holds a generated render (Naeem et al. 2020; low = collapsed)",
}


# what each gated quantity is, where it is not the stored value itself (docs/regression-gate.md)
GATED_AS = {
    "seam_jump": "the seam jump, a value below the GT's own seam jump on the same mesh read as the GT's",
    "detail_energy": "|ln(detail energy ratio)|: 0 at the GT's detail, blur and noise both above",
}
GATED_LABEL = {"seam_jump": "seam jump (>= GT's)", "detail_energy": "detail energy |ln ratio|"}


def gated_values(
    metric: str, rec, gt_per_shape: dict[str, float | None] | None = None
) -> dict[str, float | None] | None:
    """mesh id -> the per-mesh quantity the gate reads of a diagnostic record (`GATED_AS`): the
    seam jump floored at the GT's own per mesh (`gt_per_shape`, where known), the toy detail
    energy ratio as |ln ratio| (clipped as `eval.gt_diagnostics.RATIO_CLIP`), any other the value
    itself; None for a set-level record (no per-mesh values)."""
    per = getattr(rec, "per_shape", None)
    if per is None:
        return None
    if metric == "seam_jump" and gt_per_shape:
        return {
            i: (None if v is None else max(v, gt_per_shape[i]) if gt_per_shape.get(i) is not None else v)
            for i, v in per.items()
        }
    if metric == "detail_energy":
        return {
            i: None if v is None else abs(math.log(min(max(v, 1.0 / RATIO_CLIP), RATIO_CLIP))) for i, v in per.items()
        }
    return dict(per)


def gt_reference(baseline, candidate, metric: str) -> dict[str, float | None] | None:
    """The GT's own per-mesh values of a `GT_REFERENCE` diagnostic, from either file (both hold
    the same meshes' GT); None when neither records them (files before schema 3).

    Args:
        baseline, candidate: `eval.schema.MethodResult`s of the same meshes.
    """
    if metric not in GT_REFERENCE:
        return None
    for res in (baseline, candidate):
        rec = res.diagnostics.get(metric)
        if rec is not None and rec.gt_per_shape:
            return rec.gt_per_shape
    return None


@dataclass
class MeshDiagnostics:
    """One mesh's diagnostics: name -> mean over its samples (None: not defined), the main
    surface's colour family of each sample (toy shapes; empty otherwise), and name -> the GT
    texture's own value where a diagnostic has one the gate reads beside it (`GT_REFERENCE`)."""

    values: dict[str, float | None]
    families: list[str] = field(default_factory=list)
    gt: dict[str, float | None] = field(default_factory=dict)


def _hwc(texture) -> np.ndarray:
    t = texture.detach().cpu().numpy() if isinstance(texture, torch.Tensor) else np.asarray(texture)
    return np.ascontiguousarray(np.transpose(t, (1, 2, 0)), dtype=np.float32)


@dataclass(frozen=True)
class MeshGeometry:
    """What a shape's diagnostics read of its atlas, computed once for all its textures and sets:
    the seam texels, the toy layout (None: not a toy shape), the GT's detail energy, the GT
    reference of `eval.gt_diagnostics` and the GT's own seam jump."""

    seams: SeamTexels
    layout: ToyLayout | None
    gt_energy: float
    gt: GtReference
    gt_seam_jump: float | None


def mesh_geometry(shape: PreparedShape) -> MeshGeometry:
    """`MeshGeometry` of a prepared shape.

    Raises:
        ValueError: the shape's `toy.json` is unreadable or does not fit its atlas.
    """
    r = shape.resolution
    parts = load_toy_parts(shape.root, len(shape.faces))
    raster = rasterize(shape.uv, shape.faces, r)  # one rasterisation and one chart labelling for both
    charts = face_charts(shape.faces, len(shape.uv))
    layout = ToyLayout.of(shape.uv, shape.faces, r, parts, raster, charts) if parts is not None else None
    seams = seam_texels(shape.vertices, shape.faces, shape.uv, r, raster, charts)
    gt_img = np.ascontiguousarray(shape.texture, dtype=np.float32)
    return MeshGeometry(
        seams,
        layout,
        detail_energy(layout, gt_img) if layout is not None else 0.0,
        GtReference.of(TexelStencils.of(raster.texel, np.asarray(charts)[raster.face], r), gt_img),
        atlas_seam_jump(seams, gt_img),
    )


def mesh_diagnostics(shape: PreparedShape, textures: Sequence, geometry: MeshGeometry | None = None) -> MeshDiagnostics:
    """Diagnostics of the (3, R, R) float textures in [0, 1] of one shape (its samples); only
    texels covered by a chart are read.

    Args:
        geometry: `mesh_geometry(shape)` when the caller keeps it (None: computed here).

    Raises:
        ValueError: the shape's `toy.json` is unreadable or does not fit its atlas.
    """
    g = geometry if geometry is not None else mesh_geometry(shape)
    layout = g.layout
    per: dict[str, list] = {k: [] for k in DIAGNOSTICS}
    families = []
    for tex in textures:
        img = _hwc(tex)
        per["seam_jump"].append(atlas_seam_jump(g.seams, img))
        for k, v in g.gt.measure(img).items():
            per[k].append(v)
        if layout is None:
            continue
        per["part_colour"].append(part_colour_spread(layout, img))
        per["detail_energy"].append(detail_energy_ratio(layout, img, g.gt_energy))
        fam = main_surface_family(layout, img)
        families.append(fam)
        per["style_match"].append(1.0 if fam == layout.parts.style else 0.0)
    values = {k: (None if not v or any(x is None for x in v) else float(np.mean(v))) for k, v in per.items()}
    return MeshDiagnostics(values, families, {"seam_jump": g.gt_seam_jump})


def mean_defined(per_shape: dict[str, float | None]) -> tuple[float | None, int]:
    """(mean over the meshes that define it, how many do); (None, 0) when none does."""
    vals = [v for _, v in sorted(per_shape.items()) if v is not None]
    return (float(np.mean(vals)) if vals else None), len(vals)


def diagnostic_records(per_mesh: dict, ids: Sequence[str], samples: int) -> dict:
    """name -> `eval.schema.Diagnostic` over the meshes `ids` of one set, from each mesh's
    {"values": name -> value, "gt": name -> the GT's value} (`MeshDiagnostics` as JSON); a
    diagnostic no mesh defines is left out. The GT's values ride along where `GT_REFERENCE` has them."""
    out = {}
    for name, better in DIAGNOSTICS.items():
        per_shape = {sid: per_mesh[sid]["values"].get(name) for sid in ids}
        value, defined = mean_defined(per_shape)
        if not defined:
            continue
        gt_value = gt_per_shape = None
        if name in GT_REFERENCE and all("gt" in per_mesh[sid] for sid in ids):
            gt_per_shape = {sid: per_mesh[sid]["gt"].get(name) for sid in ids}
            # over the meshes that define the value itself, so the two means sit on the same meshes
            gt_value = mean_defined({sid: v for sid, v in gt_per_shape.items() if per_shape[sid] is not None})[0]
        out[name] = Diagnostic(value, per_shape, better, defined, samples, gt_value, gt_per_shape)
    return out


def texture_set_diagnostics(shapes: Sequence[PreparedShape], textures) -> dict[str, dict]:
    """mesh id -> {"values", "families", "gt"} (`MeshDiagnostics` as JSON) of a set of atlas
    textures, every sample of each shape (`pointuv evaluate --textures`); each mesh's values
    depend on its own shape and textures alone.

    Args:
        textures: (shape id, sample index) -> (3, R, R) float texture in [0, 1] in that shape's atlas.

    Raises:
        ValueError: a shape's `toy.json` is unreadable or does not fit its atlas.
    """
    by_shape: dict[str, list[int]] = {}
    for sid, k in textures:
        by_shape.setdefault(sid, []).append(int(k))
    out = {}
    for s in shapes:
        ks = sorted(by_shape.get(s.shape_id, ()))
        if not ks:
            continue
        d = mesh_diagnostics(s, [textures[(s.shape_id, k)] for k in ks])
        out[s.shape_id] = {"values": d.values, "families": d.families, "gt": d.gt}
    return out
