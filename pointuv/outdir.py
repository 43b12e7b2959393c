"""Output folders we may write into, exclusive locks on them, and workers that die with their run.

Four rules every command that writes a folder follows (`docs/outputs.md`):

1. **Ours or nothing.** `claim_output_dir(path, kind)` accepts a folder that is absent (it is
   created), empty, or carries our ownership marker `.pointuv-output`, and writes the marker.
   Any other non-empty folder, or a file, is refused with an `OutputDirError` naming it, so a
   user's files are never replaced or deleted. `legacy` recognises folders an earlier version
   wrote before the marker existed; they are adopted. It must prove the folder ours by what its
   files hold (our schema's fields inside a JSON file, `json_has_fields`; a report's own title),
   never by a common file name: a user's `index.html` or `manifest.json` is not ours.
2. **One writer at a time.** `output_lock(path, command)` holds an exclusive lock on the folder
   for the duration of a run. A second run on the same folder fails at once with
   `OutputLockedError` naming the holder's pid and command. The lock is an `flock` on
   `.pointuv-lock`, so the kernel releases it when the holder dies however it dies (`kill -9`
   included); a lock file left by a dead process is taken over, and the run says so.
3. **A file ours or nothing.** `writable_file(path, ours, overwrite=..., flag=...)` decides, before
   any work starts, whether a command may write the output file `path`: an absent path may be
   written, an existing file that `ours` recognises by its content as this command's own kind
   of output (a metrics file of pointuv's schema, a JUnit file of the gate) is replaced
   atomically, and anything else (a user's file, a dataset's manifest, a folder, a link) is
   refused with one line unless `--overwrite` says so (a folder or a link never).
4. **Workers die with their run**: `pointuv.watchdog.die_with_parent`, the pool initialiser,
   kept in a module of its own that imports nothing but the standard library.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import threading
import time
from pathlib import Path
from typing import Callable, Iterator

from pointuv.errors import PointUVError
from pointuv.io import atomic_write_json, read_json
from pointuv.watchdog import process_alive

try:
    import fcntl
except ImportError:  # Windows: the pid-file fallback below
    fcntl = None  # type: ignore[assignment]

MARKER_FILE = ".pointuv-output"
LOCK_FILE = ".pointuv-lock"


class OutputDirError(PointUVError, ValueError):
    """An output path we must not write into (not ours, or a file); the message names it."""


class OutputLockedError(OutputDirError):
    """The output folder is locked by another live run (its pid and command are in the message)."""


# --------------------------------------------------------------------------- ownership


def is_ours(path: str | Path) -> bool:
    """True if `path` is a folder carrying our ownership marker."""
    return (Path(path) / MARKER_FILE).is_file()


def claim_output_dir(path: str | Path, kind: str, legacy: Callable[[Path], bool] | None = None) -> Path:
    """Make `path` an output folder of ours (creating it), or refuse.

    Args:
        path: the output folder a command was given.
        kind: what is written there ("dataset", "samples", "train", "render", "report", ...),
            recorded in the marker.
        legacy: optional test for a folder an earlier version wrote before markers existed.

    Returns:
        `path`, now holding `.pointuv-output`.

    Raises:
        OutputDirError: `path` is a file, or a non-empty folder without our marker (nothing in
            it is touched).
    """
    path = Path(path)
    if path.is_symlink() and not path.exists():
        target = os.readlink(path)
        raise OutputDirError(
            f"{path}: output path is a symbolic link to {target}, which does not exist; create that folder, "
            "or remove the link, or give another output folder"
        )
    kinds: list[str] = []
    if path.exists():
        if not path.is_dir():
            raise OutputDirError(f"{path}: exists and is not a folder; give a new or empty folder for the output")
        marker = path / MARKER_FILE
        if marker.is_file():
            kinds = _marker_kinds(marker)
            if kind in kinds:
                return path
        elif _has_foreign_entries(path) and not (legacy is not None and legacy(path)):
            raise OutputDirError(
                f"{path}: folder is not empty and was not written by pointuv (no {MARKER_FILE}); refusing to "
                "write into it so none of its files is replaced or deleted; give a new or empty folder"
            )
    else:
        path.mkdir(parents=True, exist_ok=True)  # exist_ok: data-parallel ranks claim together
    atomic_write_json(
        path / MARKER_FILE,
        {
            "owner": "pointuv",
            "kinds": sorted(set(kinds) | {kind}),
            "note": "written by pointuv; pointuv may replace what it wrote here",
        },
    )
    return path


def json_has_fields(path: str | Path, fields: tuple[str, ...]) -> bool:
    """True if `path` is a JSON object holding every key of `fields` (a legacy folder's proof)."""
    try:
        doc = read_json(Path(path))
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return isinstance(doc, dict) and all(f in doc for f in fields)


def head_holds(path: str | Path, text: str, limit: int = 4096) -> bool:
    """True if the file `path` holds `text` within its first `limit` bytes (a report's title)."""
    try:
        with open(path, "rb") as f:
            head = f.read(limit)
    except OSError:
        return False
    return text.encode() in head


def _has_foreign_entries(path: Path) -> bool:
    """Anything but a marker being written by a concurrent claim (its temporary file)."""
    return any(not p.name.startswith(f".{MARKER_FILE}.") for p in path.iterdir())


def _marker_kinds(marker: Path) -> list[str]:
    try:
        doc = read_json(marker)
    except (OSError, ValueError):
        return []
    kinds = doc.get("kinds", []) if isinstance(doc, dict) else []
    return [k for k in kinds if isinstance(k, str)]


# --------------------------------------------------------------------------- output files


def writable_file(
    path: str | Path, ours: Callable[[Path], bool], *, overwrite: bool = False, flag: str = "--out"
) -> Path:
    """`path`, if a command may write its output file there; called before the work starts.

    Args:
        path: the output file a command was given.
        ours: True for a file this command wrote before (recognised by content, never by name:
            `json_has_fields`, `head_holds`).
        overwrite: the user's `--overwrite`: replace an existing regular file that is not ours.
        flag: the option that named `path`, for the message.

    Raises:
        OutputDirError: "FLAG PATH: <why>; not replaced ...": a folder, a link, another kind of
            file (without `overwrite`), or a path whose parent is a file.
    """
    path = Path(path)
    if path.is_symlink():
        raise OutputDirError(
            f"{flag} {path}: is a symbolic link (to {os.readlink(path)}); pointuv never writes through a link: "
            f"give the file it points to, {path.resolve()}, as {flag} to replace that file, or a new file name"
        )
    if not path.exists():
        if path.parent.exists() and not path.parent.is_dir():
            raise OutputDirError(f"{flag} {path}: its folder {path.parent} is a file")
        return path
    if not path.is_file():
        raise OutputDirError(f"{flag} {path}: exists and is not a regular file; give a new file name")
    if not overwrite and not ours(path):
        raise OutputDirError(
            f"{flag} {path}: file exists and is not one pointuv wrote for {flag}; not replaced "
            "(give a new file name, or --overwrite to replace it)"
        )
    return path


# --------------------------------------------------------------------------- lock

_held: dict[str, int] = {}  # lock files this process holds -> nesting depth
_held_guard = threading.Lock()


@contextlib.contextmanager
def output_lock(path: str | Path, command: str) -> Iterator[dict]:
    """Hold an exclusive lock on output folder `path` (created if absent) for the block.

    Re-entrant within one process. Yields the lock record ({"pid", "command", "host",
    "started", "took_over"}), where "took_over" names a dead holder whose lock file was left.

    Raises:
        OutputLockedError: another live process holds the lock (its pid and command named).
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    lock = path / LOCK_FILE
    key = str(lock.resolve())
    with _held_guard:
        if key in _held:
            _held[key] += 1
            nested = True
        else:
            nested = False
    if nested:
        try:
            yield _read_lock(lock)
        finally:
            with _held_guard:
                _held[key] -= 1
        return
    fd = _acquire(lock, path)
    try:
        prev = _read_lock(lock)
        record = {
            "pid": os.getpid(),
            "command": command,
            "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "took_over": None,
        }
        if prev.get("pid") not in (None, os.getpid()):
            record["took_over"] = f"pid {prev.get('pid')} ({prev.get('command', '?')}), no longer running"
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, json.dumps(record).encode())
        with _held_guard:
            _held[key] = 1
        yield record
    finally:
        with _held_guard:
            _held.pop(key, None)
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)  # an empty lock file: released cleanly
        _release(fd, lock)


def _acquire(lock: Path, folder: Path) -> int:
    if fcntl is not None:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OutputLockedError(_locked_message(folder, _read_lock(lock))) from None
        return fd
    # no flock: a pid file created exclusively; a file whose pid is dead is stale and replaced
    for _ in range(2):
        try:
            return os.open(lock, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            holder = _read_lock(lock)
            if holder.get("pid") is not None and process_alive(int(holder["pid"])):
                raise OutputLockedError(_locked_message(folder, holder)) from None
            stale = lock.with_name(f"{LOCK_FILE}.stale.{os.getpid()}")
            os.replace(lock, stale)
            stale.unlink()
    raise OutputLockedError(_locked_message(folder, _read_lock(lock)))


def _release(fd: int, lock: Path) -> None:
    if fcntl is not None:
        with contextlib.suppress(OSError):
            fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
    else:
        os.close(fd)
        with contextlib.suppress(OSError):
            lock.unlink()


def _read_lock(lock: Path) -> dict:
    try:
        doc = json.loads(lock.read_text() or "{}")
    except (OSError, ValueError):
        return {}
    return doc if isinstance(doc, dict) else {}


def _locked_message(folder: Path, holder: dict) -> str:
    who = f"pid {holder.get('pid', '?')}" + (f" on {holder['host']}" if holder.get("host") else "")
    return (
        f"{folder}: in use by another pointuv run ({who}, `{holder.get('command', '?')}`, since "
        f"{holder.get('started', '?')}); wait for it to finish or give another output folder"
    )
