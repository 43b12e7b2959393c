"""Calibration textures: the reference rows that give every FID / KID / LPIPS table its scale.

For a prepared test shape, the textures of four reference "methods" that need no training:

  * **oracle**: the shape's own GT texture. Rendered with `oracle_protocol(protocol)`, i.e. with
    cameras drawn independently of the real set's, it is what a perfect generator reaches at
    this N and these views: the floor of the table (not 0 at small N).
  * **retrieval**: the GT of a random training shape of the same category (any training shape
    when the category has no other), transferred through the 3D surface: every
    valid texel of the test shape takes the colour of the nearest valid texel, in 3D surface
    position, of the training shape (`scipy.spatial.cKDTree` on the prepared coord maps), then
    the texture is dilated beyond the mask as the preparation does. Realistic textures that
    ignore the shape. Same category, because the paper's tables are per category: a table's
    texture on a chair is not a realistic chair texture (on the suite's toy set, cross-category
    retrieval scored no better than noise).
  * **mean colour**: the training set's mean texel colour (pooled over every valid texel of
    every training shape), everywhere.
  * **noise**: i.i.d. uniform [0, 1) colour per texel.

Random choices are seeded by (seed, shape id, sample index) only (`pointuv.seeds.derive_seed`;
sample 0 by (seed, shape id)), never by iteration order, so a row does not depend on which shapes
are evaluated with it or in what order.
All textures are (3, R, R) float32 tensors in [0, 1] in the test shape's atlas (the layout
`eval.api.fake_features` takes).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
import torch
from scipy.spatial import cKDTree

from eval.protocol import Protocol
from pointuv.data.shape import PreparedShape
from pointuv.data.transfer import dilate
from pointuv.errors import InputDataError, SettingError
from pointuv.seeds import derive_seed, string_key

REFERENCE_ROWS = ("oracle", "retrieval", "mean-colour", "noise")
# What each reference row means: the footnote every table and figure showing it carries.
FOOTNOTES = {
    "oracle": "the test meshes' GT textures rendered from an independent camera draw: the floor a perfect "
    "generator reaches at this N (not 0 at small N)",
    "retrieval": "each test mesh textured with the GT of a random training shape, transferred through the 3D "
    "surface (nearest surface point): realistic textures that ignore the shape",
    "mean-colour": "the training set's mean texel colour everywhere: a method worse than this has learned "
    "less than the average colour",
    "noise": "uniform noise per texel: the ceiling of the scale",
}
# seed domain tags, apart from pointuv.seeds' training / sampling tags (1-5)
RETRIEVAL = 101
NOISE = 102


def oracle_protocol(protocol: Protocol) -> Protocol:
    """The protocol to render the oracle row with: the same protocol with unpaired cameras.

    Its generated renders draw their views from the stream "fake:<sample index>", which is
    independent of the real set's stream ("shared" when the protocol pairs cameras, "real"
    otherwise), so the oracle sees the GT from other viewpoints than the real set, as a
    perfect generator evaluated on fresh views would. Everything else (views, resolution,
    resize, weights) is unchanged.
    """
    return dataclasses.replace(protocol, paired_cameras=False)


def mean_texel_colour(train_shapes: Sequence[PreparedShape]) -> np.ndarray:
    """(3,) float64 mean GT colour over all valid texels of all training shapes, in [0, 1].

    Raises:
        InputDataError: no training shape, or no valid texel.
    """
    total, count = np.zeros(3), 0
    for sh in train_shapes:
        total += sh.texture[sh.mask].astype(np.float64).sum(axis=0)
        count += int(sh.mask.sum())
    if count == 0:
        raise InputDataError(f"mean texel colour: {len(train_shapes)} training shapes with no valid texel")
    return total / count


def _to_tensor(texture_hwc: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(np.asarray(texture_hwc, np.float32).transpose(2, 0, 1)))


def transfer_texture(
    target: PreparedShape, source: PreparedShape, dilate_texels: int = 4, tree: cKDTree | None = None
) -> np.ndarray:
    """Colour the target's valid texels with the source GT at the nearest source surface point.

    Args:
        target, source: prepared shapes (both in the normalised frame, coord in [-0.5, 0.5]).
        dilate_texels: rings to dilate beyond the target's mask (`data.dilate` of the preparation,
            so a shape transferred onto itself gives back its GT exactly).
        tree: a `cKDTree` of the source's valid texel coords (built when None).

    Returns:
        (R, R, 3) float32 in [0, 1] in the target's atlas (R = the target's resolution).
    """
    src_idx = np.flatnonzero(source.mask.reshape(-1))
    if len(src_idx) == 0 or not target.mask.any():
        raise InputDataError(f"texture transfer {source.shape_id!r} -> {target.shape_id!r}: a shape has no valid texel")
    tree = tree or cKDTree(source.coord.reshape(-1, 3)[src_idx])
    _, nearest = tree.query(target.coord[target.mask].astype(np.float64), k=1)
    out = np.zeros(target.texture.shape, np.float32)
    out[target.mask] = source.texture.reshape(-1, 3)[src_idx[nearest]]
    return dilate(out, target.mask, dilate_texels)


def blend_towards(texture: torch.Tensor, colour: np.ndarray, fraction: float) -> torch.Tensor:
    """A controlled degradation: (1 - fraction) * texture + fraction * colour at every texel.

    Args:
        texture: (3, R, R) float in [0, 1]; colour: (3,) in [0, 1] (e.g. `mean_texel_colour`);
        fraction: in [0, 1] (0 = unchanged, 1 = the flat colour).

    Returns:
        (3, R, R) float32 in [0, 1].
    """
    if not 0.0 <= fraction <= 1.0:
        raise SettingError(f"blend fraction must be in [0, 1], got {fraction}")
    c = torch.as_tensor(np.asarray(colour, np.float32)).view(3, 1, 1)
    return ((1.0 - fraction) * texture.float() + fraction * c).clamp(0.0, 1.0)


class CalibrationTextures:
    """The reference rows' textures for test shapes, from one training set.

    Args:
        train_shapes: the training split (retrieval sources; the mean colour is over them).
        seed: the run seed (retrieval choice and noise are seeded by (seed, shape id)).
        dilate_texels: the preparation's `data.dilate`.
    """

    def __init__(self, train_shapes: Sequence[PreparedShape], seed: int = 0, dilate_texels: int = 4):
        if not train_shapes:
            raise InputDataError("calibration textures need at least one training shape")
        self.train = sorted(train_shapes, key=lambda s: s.shape_id)
        self.seed, self.dilate_texels = int(seed), int(dilate_texels)
        self._mean: np.ndarray | None = None
        self._trees: dict[str, cKDTree] = {}

    @property
    def mean_colour(self) -> np.ndarray:
        """(3,) float64 training-set mean texel colour."""
        if self._mean is None:
            self._mean = mean_texel_colour(self.train)
        return self._mean

    def _rng(self, domain: int, shape_id: str, sample: int) -> np.random.Generator:
        keys = (string_key(shape_id),) if sample == 0 else (string_key(shape_id), int(sample))
        return np.random.default_rng(derive_seed(domain, self.seed, *keys))

    def retrieval_source(self, shape_id: str, sample: int = 0, category: str = "") -> PreparedShape:
        """The training shape whose GT textures sample `sample` of `shape_id`: uniform over the other
        training shapes of `category` (all other training shapes if it has none, or if it is ""),
        seeded by (seed, id, sample)."""
        pool = [s for s in self.train if s.shape_id != shape_id]
        pool = [s for s in pool if category and s.category == category] or pool
        if not pool:
            raise InputDataError(f"retrieval for {shape_id!r}: no other training shape to take a texture from")
        rng = self._rng(RETRIEVAL, shape_id, sample)
        return pool[int(rng.integers(len(pool)))]

    def retrieval(self, shape: PreparedShape, source: PreparedShape | None = None, sample: int = 0) -> torch.Tensor:
        """(3, R, R) float32: `source`'s GT (default: `retrieval_source(id, sample, category)`)
        transferred onto `shape`."""
        source = source or self.retrieval_source(shape.shape_id, sample, shape.category)
        if source.shape_id not in self._trees:
            self._trees[source.shape_id] = cKDTree(source.coord[source.mask].astype(np.float64))
        # the tree indexes the source's valid texels in row-major order, as transfer_texture expects
        return _to_tensor(transfer_texture(shape, source, self.dilate_texels, self._trees[source.shape_id]))

    def oracle(self, shape: PreparedShape, sample: int = 0) -> torch.Tensor:
        """(3, R, R) float32: the GT texture (render it with `oracle_protocol`)."""
        return shape.texture_tensor()

    def mean(self, shape: PreparedShape, sample: int = 0) -> torch.Tensor:
        """(3, R, R) float32: the training mean colour at every texel."""
        r = shape.resolution
        return torch.from_numpy(self.mean_colour.astype(np.float32)).view(3, 1, 1).expand(3, r, r).contiguous()

    def noise(self, shape: PreparedShape, sample: int = 0) -> torch.Tensor:
        """(3, R, R) float32 uniform [0, 1) noise, seeded by (seed, shape id, sample)."""
        rng = self._rng(NOISE, shape.shape_id, sample)
        r = shape.resolution
        return torch.from_numpy(rng.random((3, r, r), dtype=np.float32))

    def texture(self, row: str, shape: PreparedShape, sample: int = 0) -> torch.Tensor:
        """Sample `sample` of reference row `row` (one of `REFERENCE_ROWS`) for `shape` (the
        oracle and the mean colour are the same texture for every sample)."""
        if row not in REFERENCE_ROWS:
            raise SettingError(f"unknown reference row {row!r}; choose from {', '.join(REFERENCE_ROWS)}")
        return {"oracle": self.oracle, "retrieval": self.retrieval, "mean-colour": self.mean, "noise": self.noise}[row](
            shape, sample=sample
        )

    def textures(self, row: str, shapes: Sequence[PreparedShape]) -> dict[tuple[str, int], torch.Tensor]:
        """{(shape id, 0): texture} for every shape: the mapping `eval.api.fake_features` takes."""
        return {(sh.shape_id, 0): self.texture(row, sh) for sh in shapes}
