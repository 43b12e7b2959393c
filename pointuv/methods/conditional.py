"""Conditional Point-UV (paper section 5.3): both stages conditioned on a CLIP embedding.

`pointuv-text` and `pointuv-image` are Point-UV with a 768-d OpenAI CLIP ViT-L/14 embedding per
shape (text: a caption; image: a render of the shape) instead of style guidance, as the
authors' conditional networks (chair and table): the coarse net adds it to its time embedding
through Linear(768, 256)-SiLU-Linear(256, 64), the fine U-Net through Linear(768, 128)-SiLU-
Linear(128, 128). No CLIP weights are needed: the embeddings are precomputed and read from the
prepared shape folder:

    <shape_id>/clip_text.npy    float32 (M, 768) or (768,): one row per caption
    <shape_id>/clip_image.npy   float32 (M, 768) or (768,): one row per image

A training sample uses the row drawn from its sample seed; texture k of a shape uses the row
drawn from its texture seed (or `methods.<variant>.embedding_row` for all). Checkpoints of the
authors' conditional networks import with `--method pointuv-text|pointuv-image` and
`configs/paper/{chair,table}-{text,image}.yaml` (docs/authors.md).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import numpy as np
import torch

from pointuv.data.shape import DatasetError, PreparedShape
from pointuv.errors import SettingError
from pointuv.methods.pointuv import PointUV, PointUVOptions
from pointuv.seeds import derive_seed

CLIP_DIM = 768
EMBEDDINGS = ("text", "image")
_ROW = 3  # sub-stream of a seed that picks the embedding row (PointUV uses 0..2)


def embedding_file(kind: str) -> str:
    """The file name of a shape's precomputed CLIP embeddings: clip_text.npy / clip_image.npy."""
    if kind not in EMBEDDINGS:
        raise SettingError(f"embedding={kind!r}: expected one of {', '.join(EMBEDDINGS)}")
    return f"clip_{kind}.npy"


def load_embeddings(shape: PreparedShape, kind: str, dim: int = CLIP_DIM) -> np.ndarray:
    """A shape's CLIP embeddings.

    Returns:
        (M, dim) float32, M >= 1.
    Raises:
        DatasetError: the file is missing, unreadable, of another width, empty or not finite
            (naming the file).
    """
    if shape.root is None:
        raise DatasetError(f"shape {shape.shape_id!r}: no folder to read {embedding_file(kind)} from")
    path = shape.root / embedding_file(kind)
    if not path.is_file():
        raise DatasetError(
            f"{path}: missing (the CLIP {kind} embeddings of shape {shape.shape_id!r}, "
            f"float32 ({dim},) or (M, {dim}); `pointuv prepare --source authors` writes them)"
        )
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: not a readable .npy array ({e})") from None
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != dim or a.shape[0] == 0:
        raise DatasetError(
            f"{path}: CLIP {kind} embeddings must be ({dim},) or (M, {dim}) with M >= 1, got {tuple(a.shape)}"
        )
    a = a.astype(np.float32)
    if not np.isfinite(a).all():
        raise DatasetError(f"{path}: CLIP {kind} embeddings are not all finite")
    return a


@dataclasses.dataclass
class ConditionalOptions(PointUVOptions):
    """Options of `pointuv-text` / `pointuv-image` (YAML: `methods.<variant>: {...}`)."""

    embedding: str = "text"  # "text" (clip_text.npy) | "image" (clip_image.npy)
    embedding_row: int = -1  # row of every shape's file used for sampling (-1 = drawn per texture)


class ConditionalPointUV(PointUV):
    Config = ConditionalOptions

    def __init__(self, cfg, name: str | None = None):
        super().__init__(cfg, name)
        embedding_file(self.options.embedding)  # validates the kind
        for stage in ("coarse", "fine"):
            if getattr(self.cfg, stage).cond_dim != CLIP_DIM:
                raise SettingError(
                    f"method {self.variant!r} needs {stage}.cond_dim = {CLIP_DIM} (CLIP ViT-L/14), "
                    f"got {getattr(self.cfg, stage).cond_dim}"
                )
        self._embeddings: dict[tuple[str, str], np.ndarray] = {}

    def stage_config(self, stage: str) -> dict[str, Any]:
        """Point-UV's, plus which embeddings the stage is trained on (text and image do not share)."""
        return {**super().stage_config(stage), "method_class": type(self).__name__, "embedding": self.options.embedding}

    def embeddings(self, shape: PreparedShape) -> np.ndarray:
        """(M, 768) float32 embeddings of `shape` (read once per shape)."""
        key = (str(shape.root), shape.shape_id)
        if key not in self._embeddings:
            self._embeddings[key] = load_embeddings(shape, self.options.embedding)
        return self._embeddings[key]

    def _rows(self, shapes: Sequence[PreparedShape], seeds: Sequence[int], fixed: int = -1) -> torch.Tensor:
        out = []
        for shape, seed in zip(shapes, seeds):
            e = self.embeddings(shape)
            if fixed >= 0 and fixed >= len(e):
                raise DatasetError(
                    f"{shape.root / embedding_file(self.options.embedding)}: has {len(e)} rows, "
                    f"methods.{self.variant}.embedding_row is {fixed}"
                )
            out.append(e[fixed if fixed >= 0 else derive_seed(int(seed), _ROW) % len(e)])
        return torch.from_numpy(np.stack(out))

    def training_condition(self, batch: Sequence[PreparedShape], generators: Sequence[torch.Generator]) -> torch.Tensor:
        # the row comes from the sample's seed, not its stream: the diffusion noise stays as drawn
        return self._rows(batch, [g.initial_seed() for g in generators])

    def sampling_condition(self, shapes: Sequence[PreparedShape], seeds: Sequence[int]) -> torch.Tensor:
        return self._rows(shapes, seeds, self.options.embedding_row)
