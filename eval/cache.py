"""On-disk evaluation cache: features per render set, the real set, and G-buffers.

Everything is content-addressed, so a stale entry can never be read for different inputs, and
written atomically (`pointuv.io.atomic_path`), so a killed run never leaves a half-written one.
Where an entry lies and how it is marked as the cache's own is `pointuv.cache_store`'s:

    ROOT/
      features/ab/<key>.npz   "features": (V, 2048) float32 features of one mesh + texture + cameras;
                              key = sha1(protocol.feature_checksum, weights sha1, mesh sha1,
                                         texture sha1, cameras)
      real/<key>.npz          the real set of a dataset: features, groups (shape ids), views,
                              mu, sigma (float64); key = sha1(protocol.feature_checksum,
                              weights sha1, sorted (shape id, mesh sha1, texture sha1))
      gbuffer/ab/<key>.npz    G-buffers (`pointuv.render.gbuffer`)

`EvalCache(None)` is a cache that stores nothing (every lookup misses). `cache_size` and
`clean_cache` (from `pointuv.cache_store`) measure and empty a cache root, touching only the
entries above, at the paths their keys give, never through a link (`pointuv cache`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from eval.protocol import Protocol
from pointuv.cache_store import cache_entries, cache_size, clean_cache, has_entry, load_entry, save_entry
from pointuv.io import content_hash
from pointuv.render.camera import Camera
from pointuv.render.gbuffer import cameras_key


class EvalCache:
    """Feature and G-buffer cache under `root` (None = disabled)."""

    def __init__(self, root: str | Path | None):
        self.root = Path(root) if root else None

    @property
    def enabled(self) -> bool:
        return self.root is not None

    @property
    def gbuffer_dir(self) -> Path | None:
        """What to pass as `compute_gbuffer(cache_dir=...)`."""
        return self.root

    # ------------------------------------------------------------------ per render set

    @staticmethod
    def feature_key(
        protocol: Protocol, weights_sha1: str, mesh_sha1: str, texture_sha1: str, cameras: Sequence[Camera]
    ) -> str:
        return content_hash(
            {
                "protocol": protocol.feature_checksum,
                "weights": weights_sha1,
                "mesh": mesh_sha1,
                "texture": texture_sha1,
                "cameras": cameras_key(cameras),
            },
            None,
        )

    @staticmethod
    def image_key(protocol: Protocol, weights_sha1: str, image_sha1: str) -> str:
        """Key of one image's (1, D) features in folder mode (image_sha1 of its uint8 pixels)."""
        return content_hash({"protocol": protocol.feature_checksum, "weights": weights_sha1, "image": image_sha1}, None)

    def load_features(self, key: str) -> np.ndarray | None:
        """(V, D) float32 features, or None when absent (or unreadable: then recomputed)."""
        if not self.enabled:
            return None
        arrays = load_entry(self.root, "features", key, ("features",))
        return None if arrays is None else arrays["features"]

    def save_features(self, key: str, features: np.ndarray) -> None:
        if not self.enabled:
            return
        save_entry(self.root, "features", key, {"features": np.asarray(features, np.float32)})

    # ------------------------------------------------------------------ real set

    @staticmethod
    def real_set_key(protocol: Protocol, weights_sha1: str, entries: Sequence[tuple[str, str, str]]) -> str:
        """entries: (shape id, mesh sha1, GT texture sha1) of every real mesh (order-free)."""
        return content_hash(
            {"protocol": protocol.feature_checksum, "weights": weights_sha1, "shapes": sorted(map(list, entries))}, None
        )

    def has_real(self, key: str) -> bool:
        return self.enabled and has_entry(self.root, "real", key)

    def load_real(self, key: str) -> dict[str, np.ndarray] | None:
        """{"features", "groups", "views", "mu", "sigma"} or None (absent, truncated, corrupt: recomputed)."""
        if not self.enabled:
            return None
        return load_entry(self.root, "real", key, ("features", "groups", "views", "mu", "sigma"))

    def save_real(
        self, key: str, features: np.ndarray, groups: np.ndarray, views: np.ndarray, mu: np.ndarray, sigma: np.ndarray
    ) -> Path | None:
        if not self.enabled:
            return None
        # uncompressed: a 2048 x 2048 float64 covariance does not compress, and deflating it costs seconds
        return save_entry(
            self.root,
            "real",
            key,
            {
                "features": np.asarray(features, np.float32),
                "groups": np.asarray(groups).astype(str),
                "views": np.asarray(views, np.int64),
                "mu": np.asarray(mu, np.float64),
                "sigma": np.asarray(sigma, np.float64),
            },
        )


# --------------------------------------------------------------------------- size and cleaning

__all__ = ["EvalCache", "cache_entries", "cache_size", "clean_cache", "format_bytes"]


def format_bytes(n: int) -> str:
    """'142.3 MB' (decimal units, as `du -h --si`)."""
    if n < 1000:
        return f"{n} B"
    x, unit = float(n), "B"
    for unit in ("kB", "MB", "GB", "TB"):
        x /= 1000
        if x < 1000:
            break
    return f"{x:.1f} {unit}"
