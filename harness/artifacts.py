"""Artifacts of a bench run: the images the report's figures are drawn from.

    artifacts/varieties/<shape_id>/{original,coarse,smooth}.png   texture varieties (Fig. 6)
    artifacts/style_clusters/<label>/<shape_id>.png               GT renders per style cluster (Fig. 5)

plus, recorded by path only, the gallery renders (`renders/<set>/...`) of a few test shapes
taken one per category in turn, and the samples of the style ablation.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np

from eval.renders import render_views
from eval.schema import Artifacts
from harness.dataset_view import CategoryDataset, content_key, dataset_checksum
from harness.plan import SampleSet, flat_ids, round_robin
from harness.registry import STYLE_GUIDANCE, ablation_pairs
from harness.runner import StageRunner
from pointuv.config import Config
from pointuv.data.maps import coarse_map, smooth_map
from pointuv.io import save_png


class ArtifactSource(Protocol):
    """What the artifacts read of a bench run (`harness.bench.Bench` is one)."""

    cfg: Config
    out: Path
    protocol: Any  # eval.protocol.Protocol
    cache: Any  # eval.cache.EvalCache (its gbuffer_dir)
    runner: StageRunner

    @property
    def dataset(self) -> CategoryDataset: ...

    def render_paths(self, set_name: str, sid: str, k: int | None = None) -> list[Path]: ...


def collect_artifacts(bench: ArtifactSource, test_ids: dict[str, list[str]], sets: list[SampleSet]) -> Artifacts:
    """Images the figures are drawn from: gallery, varieties (Fig. 6), style clusters (Fig. 5)."""
    rel = lambda p: str(Path(p).relative_to(bench.out))  # noqa: E731
    b = bench.cfg.bench
    gallery_ids = round_robin(test_ids, b.gallery_shapes)
    art = Artifacts()
    art.real = {sid: [rel(p) for p in bench.render_paths("real", sid)] for sid in gallery_ids}
    for s in sets:
        if s.name == s.method:
            art.gallery[s.name] = {sid: [rel(p) for p in bench.render_paths(s.name, sid, 0)] for sid in gallery_ids}
    style_sets = [n for pair in ablation_pairs(STYLE_GUIDANCE) for n in pair]
    for name in dict.fromkeys(style_sets):
        s = next((x for x in sets if x.name == name), None)
        if s is not None and s.samples > 1:
            art.style_samples[name] = {
                sid: [rel(bench.render_paths(name, sid, k)[0]) for k in range(s.samples)]
                for sid in round_robin(test_ids, 2)
            }

    folder = bench.out / "artifacts"

    def run():
        out = {"varieties": [], "style_clusters": {}, "style_cluster_sizes": {}}
        for sid in round_robin(test_ids, b.variety_shapes):
            sh = bench.dataset[sid]
            cm = coarse_map(sh.points, sh.point_colors, sh.coord, sh.mask)
            sm = smooth_map(cm, sh.mask)
            files = {}
            for kind, img in (("original", sh.texture * sh.mask[..., None]), ("coarse", cm), ("smooth", sm)):
                p = folder / "varieties" / sid / f"{kind}.png"
                save_png(p, np.clip(img, 0, 1))
                files[kind] = rel(p)
            out["varieties"].append({"shape_id": sid, **files})
        train = bench.dataset.ids("train")
        by_label: dict[int, list[str]] = {}
        for sid in train:
            lab = bench.dataset.style_label(sid)
            if lab is not None:
                by_label.setdefault(int(lab), []).append(sid)
        for lab, members in sorted(by_label.items()):
            paths = []
            for sid in members[: b.cluster_examples]:
                sh = bench.dataset[sid]
                img = render_views(
                    sh, sh.texture_tensor()[None], bench.protocol, "real", [0], cache_dir=bench.cache.gbuffer_dir
                )[0, 0]
                p = folder / "style_clusters" / str(lab) / f"{sid.replace('/', '_')}.png"
                save_png(p, img.permute(1, 2, 0).numpy())
                paths.append(rel(p))
            out["style_clusters"][str(lab)] = paths
            out["style_cluster_sizes"][str(lab)] = len(members)
        return out

    result = bench.runner.run(
        "artifacts",
        "artifacts",
        {
            "data": dataset_checksum(bench.dataset, flat_ids(test_ids) + bench.dataset.ids("train")),
            "content": content_key(bench.dataset, flat_ids(test_ids) + bench.dataset.ids("train")),
            "protocol": bench.protocol.checksum,
            "bench": [b.variety_shapes, b.cluster_examples],
        },
        run,
    )
    art.varieties = result["varieties"]
    art.style_clusters = result["style_clusters"]
    art.style_cluster_sizes = result["style_cluster_sizes"]
    return art
