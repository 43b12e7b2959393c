"""Feature sets and FID / KID: the rows the metrics are computed from, and the metrics.

A `FeatureSet` is what every extraction path returns (`eval.extraction` for meshes,
`eval.image_folders` for folders of images); `compute_metrics` turns two of them into an
`EvalResult` with bootstrap intervals over groups (meshes). Its numbers leave this module as
the metrics file's result types (`eval.schema.Estimate`, via `estimate`), the one set of
result types the bench, the regression gate and the CLI share.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from eval.bootstrap import Interval, bootstrap_fid_kid
from eval.metrics import KIDResult, fid_from_features, kid_from_features
from eval.protocol import Protocol
from eval.schema import Estimate
from pointuv.io import atomic_save_npz

MIN_FID_IMAGES = 2048  # below this FID is noticeably biased (Heusel et al.; clean-fid warns too)
NEGATIVE_KID_NOTE = (
    "KID is the unbiased estimate of MMD^2 (Binkowski et al. 2018), which is >= 0; the estimate "
    "falls below 0 when the two sets are closer than its sampling noise at this N: read it as 0"
)


def estimate(value: float, interval: Interval | None, scale: float = 1.0) -> Estimate:
    """A metric and its bootstrap interval as the metrics file's `eval.schema.Estimate`, times `scale`."""
    return Estimate(
        value * scale,
        interval.low * scale if interval else None,
        interval.high * scale if interval else None,
        interval.n_boot if interval else 0,
    )


@dataclass
class FeatureSet:
    """Features of a set of images and where each row came from.

    Attributes:
        features: (N, D) float32 Inception pool3 features.
        groups: (N,) str, the mesh id of each row (the image's path in folder mode): the unit
            the bootstrap resamples.
        views: (N,) int64 view index; samples: (N,) int64 generated-sample index (0 for real).
    """

    features: np.ndarray
    groups: np.ndarray
    views: np.ndarray
    samples: np.ndarray

    @property
    def n_images(self) -> int:
        return int(len(self.features))

    @property
    def n_groups(self) -> int:
        return int(len(np.unique(self.groups)))

    def save(self, path: str | Path) -> Path:
        return atomic_save_npz(
            path, features=self.features, groups=self.groups.astype(str), views=self.views, samples=self.samples
        )

    @classmethod
    def load(cls, path: str | Path) -> "FeatureSet":
        with np.load(path, allow_pickle=False) as z:
            return cls(z["features"], z["groups"], z["views"], z["samples"])

    @classmethod
    def concat(cls, parts: Sequence["FeatureSet"]) -> "FeatureSet":
        return cls(
            *(np.concatenate([getattr(p, k) for p in parts]) for k in ("features", "groups", "views", "samples"))
        )

    def subset(self, groups: Sequence[str]) -> "FeatureSet":
        """The rows whose group (mesh id) is in `groups`, in their original order."""
        keep = np.isin(self.groups, np.asarray(list(groups), dtype=str))
        return FeatureSet(self.features[keep], self.groups[keep], self.views[keep], self.samples[keep])


@dataclass
class EvalResult:
    """FID / KID of generated renders against real renders under one protocol.

    Attributes:
        protocol: the protocol the numbers were made under.
        weights_sha1: Inception weights file checksum.
        fid: FID on the full sets. kid: KID (unscaled) with its subset mean / std.
        fid_interval, kid_interval: bootstrap over meshes (None when bootstrap = 0).
        real, fake: the features (kept for bootstrap, regression checks, re-analysis).
        bootstrap_seed: seed of the mesh resampling.
        warnings: what a reader of the numbers must know (small N, shrunk KID subsets, ...).
    """

    protocol: Protocol
    weights_sha1: str
    fid: float
    kid: KIDResult
    fid_interval: Interval | None
    kid_interval: Interval | None
    real: FeatureSet
    fake: FeatureSet
    bootstrap_seed: int = 0
    warnings: list[str] = field(default_factory=list)
    group_unit: str = "meshes"

    @property
    def n_meshes(self) -> int:
        """Distinct groups (meshes; in folder mode, images) over both sets."""
        return int(len(np.unique(np.concatenate([self.real.groups, self.fake.groups]))))

    @property
    def samples_per_mesh(self) -> float:
        return self.fake.n_images / max(1, self.fake.n_groups * self.protocol.views)

    def estimates(self) -> tuple[Estimate, Estimate]:
        """(fid, kid) as the metrics file's `eval.schema.Estimate` (KID unscaled)."""
        return estimate(self.fid, self.fid_interval), estimate(self.kid.mean, self.kid_interval)

    def to_json(self) -> dict:
        """JSON-ready summary (no features): protocol name + checksum, weights, N, seeds, intervals."""
        return {
            "protocol": self.protocol.to_json(),
            "weights": {"inception_sha1": self.weights_sha1},
            "fid": dataclasses.asdict(estimate(self.fid, self.fid_interval)),
            "kid": dataclasses.asdict(estimate(self.kid.mean, self.kid_interval)),
            "kid_x100": dataclasses.asdict(estimate(self.kid.mean, self.kid_interval, 100.0)),
            "kid_subsets": {"subsets": self.kid.subsets, "subset_size": self.kid.subset_size, "std": self.kid.std},
            "bootstrap": {
                "fid": self.fid_interval.to_json() if self.fid_interval else None,
                "kid": self.kid_interval.to_json() if self.kid_interval else None,
            },
            "n_meshes": self.n_meshes if self.group_unit == "meshes" else None,
            "bootstrap_unit": self.group_unit,
            "n_real": self.real.n_images,
            "n_fake": self.fake.n_images,
            "samples_per_mesh": self.samples_per_mesh,
            "seeds": {
                "camera_seed": self.protocol.camera_seed,
                "kid_seed": self.kid.seed,
                "bootstrap_seed": self.bootstrap_seed,
                "camera_rule": self.protocol.camera_rule,
            },
            "warnings": list(self.warnings),
        }

    def summary(self) -> str:
        """A few lines for a terminal: protocol, N, FID and KID x 10^2 with intervals, warnings."""

        def iv(x: Interval | None, scale: float = 1.0) -> str:
            return f" [{x.low * scale:.2f}, {x.high * scale:.2f}]" if x else ""

        lines = [
            f"protocol {self.protocol.label} (checksum {self.protocol.checksum}); "
            f"Inception sha1 {self.weights_sha1[:12]}",
            (f"N: {self.n_meshes} meshes, " if self.group_unit == "meshes" else "N: ")
            + f"{self.real.n_images} real images, {self.fake.n_images} generated images",
            (
                f"FID {self.fid:.2f}{iv(self.fid_interval)}   "
                f"KID x 10^2 {100 * self.kid.mean:.2f}{iv(self.kid_interval, 100)}"
            )
            + (
                f"   (95% bootstrap over {self.group_unit}, {self.fid_interval.n_boot} resamples, "
                f"seed {self.bootstrap_seed})"
                if self.fid_interval
                else ""
            ),
        ]
        if self.kid.mean < 0 or (self.kid_interval is not None and self.kid_interval.low < 0):
            lines.append(f"note: {NEGATIVE_KID_NOTE}")
        return "\n".join(lines + [f"warning: {w}" for w in self.warnings])


def _size_warnings(protocol: Protocol, n_real: int, n_fake: int) -> list[str]:
    out = []
    if min(n_real, n_fake) < MIN_FID_IMAGES:
        out.append(
            f"FID from {n_real} real / {n_fake} generated images (< {MIN_FID_IMAGES}) is biased upward; "
            "compare only at equal N"
        )
    m = protocol.kid_subset_size_for(n_real, n_fake)
    if m < protocol.kid_subset_size:
        out.append(f"KID subsets of {m} images (fewer than the protocol's {protocol.kid_subset_size})")
    return out


def compute_metrics(
    real: FeatureSet,
    fake: FeatureSet,
    protocol: Protocol,
    *,
    weights_sha1: str | None = None,
    bootstrap: int = 0,
    bootstrap_seed: int = 0,
    notes: Iterable[str] = (),
    group_unit: str = "meshes",
) -> EvalResult:
    """FID, KID and bootstrap intervals of two feature sets (float64 throughout).

    Args:
        real, fake: features with their groups (meshes, or files).
        protocol: gives the KID settings and is recorded in the result.
        weights_sha1: of the Inception weights the features came from; None = the protocol's
            `weights_sha1`, which every extraction path checks its weights file against.
        bootstrap: resamples over groups (0 = no intervals); bootstrap_seed: their seed.
        notes: extra warnings to carry (e.g. from image loading).
        group_unit: what a group is ("meshes", or "images" in folder mode), for reports.
    """
    weights_sha1 = protocol.weights_sha1 if weights_sha1 is None else weights_sha1
    fid = fid_from_features(real.features, fake.features)
    kid = kid_from_features(
        real.features,
        fake.features,
        subsets=protocol.kid_subsets,
        subset_size=protocol.kid_subset_size,
        seed=protocol.kid_seed,
        degree=protocol.kid_degree,
        coef0=protocol.kid_coef0,
    )
    intervals = None
    if bootstrap > 0 and min(real.n_groups, fake.n_groups) >= 2:
        intervals = bootstrap_fid_kid(
            real.features,
            real.groups,
            fake.features,
            fake.groups,
            bootstrap,
            bootstrap_seed,
            kid_degree=protocol.kid_degree,
            kid_coef0=protocol.kid_coef0,
        )
    warnings = _size_warnings(protocol, real.n_images, fake.n_images) + list(notes)
    if bootstrap > 0 and intervals is None:
        warnings.append(f"no interval: fewer than 2 {group_unit} per set, or half of them hold fewer than 2 images")
    fid_iv, kid_iv = intervals if intervals else (None, None)
    return EvalResult(
        protocol=protocol,
        weights_sha1=weights_sha1,
        fid=fid,
        kid=kid,
        fid_interval=fid_iv,
        kid_interval=kid_iv,
        real=real,
        fake=fake,
        bootstrap_seed=bootstrap_seed,
        warnings=warnings,
        group_unit=group_unit,
    )
