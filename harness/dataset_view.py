"""The bench's view of its data: one category of a prepared dataset, and how it came to be.

`prepare_bench_data` makes the dataset a run evaluates (the toy set + preparation, a folder of
meshes or ShapeNetCore v2 to prepare, or an already prepared `--data`) and returns it as a
`BenchData` value: the `CategoryDataset`, its kind ("toy", "meshes", "shapenet") and the
shapes preparation skipped. `dataset_checksum` is what a metrics file records of the data;
it covers the frame the shapes were prepared in (`PreparedDataset.normalisation`) where that
is not the default unit cube, since cameras at the protocol's radius frame another frame
differently. `content_key` is what a stage's key takes of the data: the content of the
prepared files it reads (`pointuv.data.content`), so a shape edited after preparation, or a
`--data` holding other files under the same manifest, redoes exactly the stages that read it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from eval.schema import Skip
from harness.runner import StageRunner
from pointuv.config import Config, to_dict
from pointuv.data.content import PARTS, ContentIndex
from pointuv.data.prepare import prepare
from pointuv.data.shape import NORMALISATION_UNIT_CUBE, PreparedDataset
from pointuv.data.toyset import TOYSET_VERSION, generate_toyset
from pointuv.errors import MissingInputError
from pointuv.io import content_hash


class CategoryDataset(PreparedDataset):
    """A prepared dataset seen through one category (None = every category)."""

    def __init__(self, root: str | Path, category: str | None = None):
        super().__init__(root)
        self.category = None if category in (None, "", "all") else category
        self.content_index = ContentIndex()  # the bench gives it its run's index file

    def category_of(self, shape_id: str) -> str:
        return str(self.manifest.get(shape_id, {}).get("category") or shape_id.split("/")[0])

    def ids(self, split: str | None = None) -> list[str]:
        ids = super().ids(split)
        return ids if self.category is None else [i for i in ids if self.category_of(i) == self.category]


def dataset_checksum(ds: CategoryDataset, ids: Sequence[str]) -> str:
    """Hash of the prepared inputs of `ids`: source and data-config hashes, split, category."""
    rows = [
        [
            i,
            ds.manifest[i].get("source_hash"),
            ds.manifest[i].get("config_hash"),
            ds.manifest[i].get("split"),
            ds.category_of(i),
        ]
        for i in sorted(ids)
    ]
    frame = ds.normalisation
    # the unit cube is what every earlier checksum implied: it stays out, so they keep meaning
    return (
        content_hash(rows)
        if frame in (NORMALISATION_UNIT_CUBE, "")
        else content_hash({"rows": rows, "normalisation": frame})
    )


def content_key(ds: CategoryDataset, ids: Sequence[str], parts: Sequence[str] = PARTS) -> str:
    """Hash of what a stage reads of the shapes `ids`: the content of their prepared files
    (`parts` of `pointuv.data.content.PARTS`), category, style label and split, and the frame.

    Raises:
        pointuv.data.shape.DatasetError: a prepared file is missing or unreadable.
    """
    rows = []
    for i in sorted(ids):
        content = ds.content_index.content(ds.shape_dir(i))
        rows.append(
            [i, ds.category_of(i), ds.style_label(i), ds.manifest[i].get("split"), *[content[p] for p in parts]]
        )
    ds.content_index.save()
    return content_hash({"rows": rows, "parts": list(parts), "normalisation": ds.normalisation})


def source_listing(root: Path, exclude: Path) -> str:
    """Hash of every file under a source root (relative path, size, modification time), the
    folder `exclude` (the prepared output, when it lies inside) left out."""
    skip = exclude.resolve()
    rows = []
    for dirpath, dirnames, filenames in os.walk(root):
        d = Path(dirpath)
        dirnames[:] = sorted(n for n in dirnames if (d / n).resolve() != skip)
        for name in sorted(filenames):
            try:
                st = (d / name).stat()
            except OSError:
                continue  # a dangling link: preparation names it
            rows.append([os.fsencode((d / name).relative_to(root)).hex(), st.st_size, st.st_mtime_ns])
    return content_hash(rows)


SHAPENET_SOURCES = (
    "models/model_normalized.obj",  # ShapeNetCore v2
    "/uv_texture_512.obj",
)  # the authors' preprocessed ShapeNet (`--source authors`)


def is_shapenet(ds: PreparedDataset) -> bool:
    """Prepared from ShapeNetCore v2 (`<synset>/<model>/models/model_normalized.obj` sources) or
    from the authors' preprocessed ShapeNet (`uv_model_512/<synset>/<id>/uv_texture_512.obj`)."""
    sources = [str(v.get("source", "")).replace("\\", "/") for v in ds.manifest.values()]
    return bool(sources) and all(s.endswith(SHAPENET_SOURCES) for s in sources)


@dataclass
class BenchData:
    """The dataset a bench run evaluates.

    Attributes:
        dataset: the prepared dataset seen through `cfg.category`.
        kind: "toy" (generated toy set), "meshes" (a folder of meshes) or "shapenet".
        skipped: shapes preparation failed on or skipped, for the metrics file.
    """

    dataset: CategoryDataset
    kind: str
    skipped: list[Skip] = field(default_factory=list)


def prepare_bench_data(
    cfg: Config, runner: StageRunner, out: Path, data: Path | None = None, source: str = "auto", progress: bool = False
) -> BenchData:
    """Toy set + preparation (data None), preparation of a mesh / ShapeNet folder into OUT/data,
    or a prepared `data` used in place; stages `toyset` and `prepare` are resumable."""
    category = None if cfg.category in ("", "all") else cfg.category
    if data is not None and (Path(data) / "manifest.json").is_file():
        kind = "shapenet" if is_shapenet(PreparedDataset(data)) else "meshes"
        return BenchData(CategoryDataset(data, category), kind)
    if data is None:
        kind, src, layout = "toy", out / "toyset", "meshes"
        runner.run(
            "toyset",
            "toyset",
            {"toyset": to_dict(cfg.toyset), "version": TOYSET_VERSION},
            lambda: len(generate_toyset(cfg.toyset, src, progress=progress)["shapes"]),
        )
    else:
        src = Path(data)
        if not src.is_dir():
            raise MissingInputError(f"{src}: --data folder not found")
        layout = (
            source
            if source != "auto"
            else ("shapenet" if any(src.glob("0*/*/models/model_normalized.obj")) else "meshes")
        )
        kind = "shapenet" if layout == "shapenet" else "meshes"
    data_dir = out / "data"

    def run_prepare():
        summary = prepare(cfg, layout, src, data_dir, category=cfg.category or "all", progress=progress)
        return {"prepared": summary.num_prepared, "failed": summary.failed, "skipped": summary.skipped}

    # a toy source is named by what made it (the run folder may have moved), others by path;
    # the files' sizes and times say when one was edited (preparation itself is incremental)
    src_id = "toyset" if kind == "toy" else str(Path(src).resolve())
    result = (
        runner.run(
            "prepare",
            "prepare",
            {
                "data": to_dict(cfg.data),
                "source": src_id,
                "kind": layout,
                "category": cfg.category,
                "files": source_listing(Path(src), data_dir),
                "upstream": (runner.read("toyset") or {}).get("input_hash"),
            },
            run_prepare,
        )
        or {}
    )
    skipped = [Skip("prepare", sid, why) for sid, why in result.get("failed", {}).items()]
    skipped += [Skip("prepare", path, why) for path, why in result.get("skipped", {}).items()]
    return BenchData(CategoryDataset(data_dir, category), kind, skipped)
