"""Content keys (`pointuv.data.content`, `harness.dataset_view.content_key`): every array and file a
part names is in its hash, by value or bytes, never by path; the style label is in a key."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from harness.dataset_view import CategoryDataset, content_key
from pointuv.data.content import ALL_PARTS, shape_content
from pointuv.data.shape_folder import write_shape_dir


def _shape(d: Path, seed: int = 0) -> Path:
    r, k = 4, 5
    rng = np.random.default_rng(seed)
    arrays = dict(
        coord=rng.random((r, r, 3), np.float32),
        normal=rng.random((r, r, 3), np.float32),
        mask=np.ones((r, r), bool),
        texture=rng.random((r, r, 3), np.float32),
        xyz=rng.random((k, 3), np.float32),
        point_normal=rng.random((k, 3), np.float32),
        color=rng.random((k, 3), np.float32),
        texel=np.zeros((k, 2), np.int64),
        vertices=np.eye(3, dtype=np.float32),
        faces=np.array([[0, 1, 2]]),
        uv=np.eye(3, 2, dtype=np.float32),
    )
    write_shape_dir(d, arrays, {"shape_id": "chair/a", "category": "chair"})
    return d


def _changed(before: dict, after: dict) -> set[str]:
    return {p for p in ALL_PARTS if before[p] != after[p]}


def test_the_atlas_uv_is_geometry(tmp_path):
    d = _shape(tmp_path / "s")
    before = shape_content(d)
    atlas = dict(np.load(d / "atlas.npz"))
    np.savez_compressed(d / "atlas.npz", **{**atlas, "uv": atlas["uv"] + 0.25})
    assert _changed(before, shape_content(d)) == {"geometry"}


def test_an_optional_file_is_hashed_by_its_bytes(tmp_path):
    d = _shape(tmp_path / "s")
    (d / "texture_hom.png").write_bytes(b"\x89PNG one")
    before = shape_content(d)
    (d / "texture_hom.png").write_bytes(b"\x89PNG two")  # same path, other bytes
    assert _changed(before, shape_content(d)) == {"texture"}
    copy = tmp_path / "elsewhere" / "s"
    shutil.copytree(d, copy)  # same bytes, other path
    assert shape_content(copy) == shape_content(d)


def test_toy_parts_are_their_own_part(tmp_path):
    d = _shape(tmp_path / "s")
    before = shape_content(d)
    assert before["parts"] == ""
    (d / "toy.json").write_text(json.dumps({"style": "white"}))
    with_parts = shape_content(d)
    assert _changed(before, with_parts) == {"parts"}
    (d / "toy.json").write_text(json.dumps({"style": "red"}))
    assert _changed(with_parts, shape_content(d)) == {"parts"}


def _dataset(root: Path, label: int) -> CategoryDataset:
    _shape(root / "chair" / "a")
    (root / "manifest.json").write_text(json.dumps({"chair/a": {"status": "prepared", "category": "chair"}}))
    (root / "splits.json").write_text(json.dumps({"train": ["chair/a"], "test": []}))
    (root / "style.json").write_text(json.dumps({"labels": {"chair/a": label}}))
    return CategoryDataset(root)


def test_the_style_label_is_in_the_key(tmp_path):
    a, b = _dataset(tmp_path / "a", 1), _dataset(tmp_path / "b", 2)
    if a.style_label("chair/a") == b.style_label("chair/a"):
        pytest.fail(f"the fixture's style.json is not read: labels {a.style_label('chair/a')}")
    assert content_key(a, ["chair/a"]) != content_key(b, ["chair/a"])
    assert content_key(a, ["chair/a"]) == content_key(_dataset(tmp_path / "c", 1), ["chair/a"])
