"""On-disk evaluation cache: features per render set, the real set, and G-buffers.

Everything is content-addressed, so a stale entry can never be read for different inputs, and
written atomically (`pointuv.io.atomic_path`), so a killed run never leaves a half-written one:

    ROOT/
      features/ab/<key>.npy   (V, 2048) float32 features of one mesh + texture + cameras;
                              key = sha1(protocol.feature_checksum, weights sha1, mesh sha1,
                                         texture sha1, cameras)
      real/<key>.npz          the real set of a dataset: features, groups (shape ids), views,
                              mu, sigma (float64); key = sha1(protocol.feature_checksum,
                              weights sha1, sorted (shape id, mesh sha1, texture sha1))
      gbuffer/ab/<key>.npz    G-buffers (`pointuv.render.gbuffer`)

`EvalCache(None)` is a cache that stores nothing (every lookup misses). `cache_size` and
`clean_cache` measure and empty a cache root, touching only the entries above (`pointuv cache`).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Sequence

import numpy as np

from eval.protocol import Protocol
from pointuv.errors import MissingInputError
from pointuv.io import atomic_path, content_hash, load_npz_or_none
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

    def _feature_file(self, key: str) -> Path:
        return self.root / "features" / key[:2] / f"{key}.npy"

    def load_features(self, key: str) -> np.ndarray | None:
        """(V, D) float32 features, or None when absent (or unreadable: then recomputed)."""
        if not self.enabled or not self._feature_file(key).is_file():
            return None
        try:
            return np.load(self._feature_file(key), allow_pickle=False)
        except (OSError, ValueError, EOFError):
            return None

    def save_features(self, key: str, features: np.ndarray) -> None:
        if not self.enabled:
            return
        with atomic_path(self._feature_file(key)) as tmp:
            np.save(tmp, np.asarray(features, np.float32), allow_pickle=False)

    # ------------------------------------------------------------------ real set

    @staticmethod
    def real_set_key(protocol: Protocol, weights_sha1: str, entries: Sequence[tuple[str, str, str]]) -> str:
        """entries: (shape id, mesh sha1, GT texture sha1) of every real mesh (order-free)."""
        return content_hash(
            {"protocol": protocol.feature_checksum, "weights": weights_sha1, "shapes": sorted(map(list, entries))}, None
        )

    def _real_file(self, key: str) -> Path:
        return self.root / "real" / f"{key}.npz"

    def has_real(self, key: str) -> bool:
        return self.enabled and self._real_file(key).is_file()

    def load_real(self, key: str) -> dict[str, np.ndarray] | None:
        """{"features", "groups", "views", "mu", "sigma"} or None."""
        if not self.enabled or not self._real_file(key).is_file():
            return None
        keys = ("features", "groups", "views", "mu", "sigma")
        arrays = load_npz_or_none(self._real_file(key), keys)  # truncated / corrupt: None, recomputed
        return None if arrays is None else {k: arrays[k] for k in keys}

    def save_real(
        self, key: str, features: np.ndarray, groups: np.ndarray, views: np.ndarray, mu: np.ndarray, sigma: np.ndarray
    ) -> Path | None:
        if not self.enabled:
            return None
        path = self._real_file(key)
        # uncompressed: a 2048 x 2048 float64 covariance does not compress, and deflating it costs seconds
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(
                    fh,
                    features=np.asarray(features, np.float32),
                    groups=np.asarray(groups).astype(str),
                    views=np.asarray(views, np.int64),
                    mu=np.asarray(mu, np.float64),
                    sigma=np.asarray(sigma, np.float64),
                )
        return path


# --------------------------------------------------------------------------- size and cleaning

CACHE_SUBFOLDERS = ("features", "real", "gbuffer")
# what this module and `pointuv.render.gbuffer` write: <hex key>.npy / .npz, and the temporary
# files `pointuv.io.atomic_path` leaves when a run is killed (.<hex key>.<host>-<pid>.<random>.tmp.npy)
_ENTRY = re.compile(r"^(?:[0-9a-f]{16,40}|\.[0-9a-f]{16,40}\.[^/]*\.tmp)\.(?:npy|npz)$")


def cache_entries(root: str | Path) -> tuple[list[Path], list[Path]]:
    """(entries this cache wrote, other files) under a cache root's `CACHE_SUBFOLDERS`; files
    elsewhere under the root are neither listed nor touched."""
    ours, other = [], []
    for sub in CACHE_SUBFOLDERS:
        folder = Path(root) / sub
        if not folder.is_dir():
            continue
        for p in sorted(folder.rglob("*")):
            if p.is_file() or p.is_symlink():
                (ours if p.is_file() and not p.is_symlink() and _ENTRY.match(p.name) else other).append(p)
    return ours, other


def cache_size(root: str | Path | None) -> int:
    """Bytes held by the cache's own entries (0 for a disabled or absent cache)."""
    if not root or not Path(root).is_dir():
        return 0
    return sum(p.stat().st_size for p in cache_entries(root)[0])


def clean_cache(root: str | Path) -> tuple[int, int, list[Path]]:
    """Delete the cache's own entries under `root` and the folders they leave empty.

    Returns:
        (files deleted, bytes freed, files kept because this cache did not write them).

    Raises:
        FileNotFoundError: `root` is not a folder.
    """
    root = Path(root)
    if not root.is_dir():
        raise MissingInputError(f"{root}: cache folder not found")
    ours, other = cache_entries(root)
    freed = 0
    for p in ours:
        freed += p.stat().st_size
        p.unlink()
    for sub in CACHE_SUBFOLDERS:  # deepest first; a folder still holding anything stays
        folder = root / sub
        if folder.is_dir():
            for d in sorted((d for d in folder.rglob("*") if d.is_dir()), key=lambda d: -len(d.parts)) + [folder]:
                if not any(d.iterdir()):
                    d.rmdir()
    return len(ours), freed, other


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
