"""The evaluation cache's entries on disk: where the entry of a key lies, how it is written with
its mark, and how a cache root is measured and emptied touching only those entries.

Layout under a cache root (`eval.cache` says what each area holds):

    ROOT/features/<key[:2]>/<key>.npz
    ROOT/real/<key>.npz
    ROOT/gbuffer/<key[:2]>/<key>.npz

A key is 40 hex digits (`pointuv.io.content_hash(..., None)`). Every entry holds, beside its
arrays, the array `CACHE_KEY` = its own key, written with it in one atomic rename, and every
folder this module creates holds an empty `FOLDER_MARK`. A file is the cache's own only when it
is a regular file at the path its key gives (the right area, the right fan-out folder, flat
where the area is flat) and holds that key, or is a temporary `pointuv.io.atomic_path` left for
such a path when its writer was killed. `clean` deletes exactly those, and removes a folder
only when it carries the mark and holds nothing else. Nothing is reached through a symbolic
link: each folder is opened relative to its parent's descriptor with `O_NOFOLLOW`, so a link
put in place of a folder (even while cleaning runs) is listed as kept, never entered.
"""

from __future__ import annotations

import os
import re
import stat
import zipfile
import zlib
from pathlib import Path
from typing import Mapping

import numpy as np

from pointuv.errors import MissingInputError
from pointuv.io import atomic_path, is_stale_temporary, load_npz_or_none

CACHE_KEY = "cache_key"
FOLDER_MARK = ".pointuv-cache"
# area -> whether its entries are fanned out into <key[:2]>/ folders
AREAS: dict[str, bool] = {"features": True, "real": False, "gbuffer": True}
_KEY = re.compile(r"[0-9a-f]{40}")
_ENTRY = re.compile(r"([0-9a-f]{40})\.npz")
_TEMPORARY = re.compile(r"\.([0-9a-f]{40})\..*\.tmp\.npz")
_DIR_FLAGS = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW


def entry_path(root: str | Path, area: str, key: str) -> Path:
    """The one path the entry of `key` in `area` may have under `root`."""
    if area not in AREAS:
        raise ValueError(f"unknown cache area {area!r}; one of {sorted(AREAS)}")
    if not _KEY.fullmatch(key):
        raise ValueError(f"cache key {key!r} is not 40 hex digits")
    folder = Path(root) / area
    return (folder / key[:2] if AREAS[area] else folder) / f"{key}.npz"


def save_entry(root: str | Path, area: str, key: str, arrays: Mapping[str, np.ndarray]) -> Path:
    """Write the entry of `key` (uncompressed .npz of `arrays` plus its key), atomically; the
    folders it needs are created with their mark."""
    if CACHE_KEY in arrays:
        raise ValueError(f"{CACHE_KEY!r} is the entry's own field")
    path = entry_path(root, area, key)
    _make_folders(Path(root), path.parent)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays, **{CACHE_KEY: np.array(key)})
    return path


def load_entry(root: str | Path, area: str, key: str, keys: tuple[str, ...]) -> dict[str, np.ndarray] | None:
    """The arrays of the entry of `key`, or None when it is absent, unreadable, lacks one of
    `keys`, or is not the entry of `key` (the caller recomputes and rewrites it)."""
    path = entry_path(root, area, key)
    if not path.is_file():
        return None
    arrays = load_npz_or_none(path, keys + (CACHE_KEY,))
    if arrays is None or str(arrays.pop(CACHE_KEY)) != key:
        return None
    return arrays


def has_entry(root: str | Path, area: str, key: str) -> bool:
    """True if the entry of `key` is there and holds its key (its other arrays are not read)."""
    path = entry_path(root, area, key)
    try:
        with open(path, "rb") as fh:
            return _holds_key(fh, key)
    except OSError:
        return False


def _holds_key(fh, key: str) -> bool:
    """True if the open .npz `fh` holds `CACHE_KEY` = `key` (only that member is read)."""
    try:
        with np.load(fh, allow_pickle=False) as z:
            if CACHE_KEY not in z.files:
                return False
            stored = z[CACHE_KEY]
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile, zlib.error):
        return False
    return stored.shape == () and str(stored) == key


def _make_folders(root: Path, folder: Path) -> None:
    """Create `folder` (under `root`), marking each folder of the cache's layout it creates."""
    root.mkdir(parents=True, exist_ok=True)
    for part in folder.relative_to(root).parts:
        root = root / part
        try:
            root.mkdir()
        except FileExistsError:
            continue  # there before (ours or not), or made by a concurrent writer, who marks it
        with open(root / FOLDER_MARK, "wb"):
            pass


# --------------------------------------------------------------------------- listing and cleaning


class _Walk:
    """One pass over a cache root's areas: what is the cache's own, what is kept, and (when
    `delete`) the deletion of the former and of the marked folders they leave empty."""

    def __init__(self, root: Path, delete: bool):
        self.root, self.delete = root, delete
        self.ours: list[Path] = []
        self.other: list[Path] = []
        self.freed = 0

    def run(self) -> "_Walk":
        root_fd = os.open(self.root, os.O_RDONLY | os.O_DIRECTORY)  # the root the user named may be a link
        try:
            for area, fanned in AREAS.items():
                self._folder(root_fd, area, self.root / area, fanned, None)
        finally:
            os.close(root_fd)
        return self

    def _folder(self, parent_fd: int, name: str, path: Path, fanned: bool, prefix: str | None) -> None:
        try:
            fd = os.open(name, _DIR_FLAGS, dir_fd=parent_fd)
        except FileNotFoundError:
            return
        except OSError:  # a link (ELOOP) or a file (ENOTDIR) where a folder of the layout goes
            self.other.append(path)
            return
        try:
            with os.scandir(fd) as it:
                names = sorted(e.name for e in it)
            for n in names:
                if n == FOLDER_MARK:
                    continue
                st = os.stat(n, dir_fd=fd, follow_symlinks=False)
                if stat.S_ISDIR(st.st_mode) and fanned and re.fullmatch(r"[0-9a-f]{2}", n):
                    self._folder(fd, n, path / n, False, n)
                elif stat.S_ISREG(st.st_mode) and self._is_entry(fd, n, path, prefix, fanned):
                    self.ours.append(path / n)
                    if self.delete:
                        os.unlink(n, dir_fd=fd)
                        self.freed += st.st_size
                else:
                    self.other.append(path / n)
            if FOLDER_MARK not in names and names == [] and prefix is not None:
                self.other.append(path)  # an empty folder the cache did not make: kept
            emptied = self.delete and set(os.listdir(fd)) == {FOLDER_MARK}
        finally:
            os.close(fd)
        if emptied:
            os.unlink(os.path.join(name, FOLDER_MARK), dir_fd=parent_fd)
            os.rmdir(name, dir_fd=parent_fd)

    def _is_entry(self, fd: int, name: str, path: Path, prefix: str | None, fanned: bool) -> bool:
        """A file at the path its key gives (`prefix` = the fan-out folder it lies in, None for a
        flat area's files; a fanned area's files directly in it are not entries) that holds that key,
        or a killed writer's temporary of such a path."""
        if fanned:
            return False
        m = _ENTRY.fullmatch(name) or _TEMPORARY.fullmatch(name)
        if m is None or (prefix is not None and m.group(1)[:2] != prefix):
            return False
        if m.re is _TEMPORARY:
            return is_stale_temporary(name, f"{m.group(1)}.npz")
        try:
            fh = os.fdopen(os.open(name, os.O_RDONLY | os.O_NOFOLLOW, dir_fd=fd), "rb")
        except OSError:
            return False
        with fh:
            return _holds_key(fh, m.group(1))


def cache_entries(root: str | Path) -> tuple[list[Path], list[Path]]:
    """(entries the cache wrote, other files and folders it keeps) in a cache root's areas;
    what lies elsewhere under the root is neither listed nor touched."""
    walk = _Walk(Path(root), delete=False).run()
    return walk.ours, walk.other


def cache_size(root: str | Path | None) -> int:
    """Bytes held by the cache's own entries (0 for a disabled or absent cache)."""
    if not root or not Path(root).is_dir():
        return 0
    return sum(p.stat().st_size for p in cache_entries(root)[0])


def clean_cache(root: str | Path) -> tuple[int, int, list[Path]]:
    """Delete the cache's own entries under `root` and the marked folders they leave empty.

    Returns:
        (entries deleted, bytes freed, files and folders kept because the cache did not write them).

    Raises:
        MissingInputError: `root` is not a folder (a FileNotFoundError).
    """
    root = Path(root)
    if not root.is_dir():
        raise MissingInputError(f"{root}: cache folder not found")
    walk = _Walk(root, delete=True).run()
    return len(walk.ours), walk.freed, walk.other
