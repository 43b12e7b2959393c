"""The project's error types share one base, and OS errors get one readable line.

Every expected failure the project raises (bad config, bad mesh, bad checkpoint, a folder
that is not ours, ...) derives from `PointUVError` as well as from the builtin it always
derived from (`ValueError`, `KeyError`, `RuntimeError`), so callers that catch the builtin
keep working while `harness.cli.main.main` catches exactly the project's own errors and lets a
real bug (a stray `KeyError` in our code) surface as a traceback.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

# OS errors that are the user's environment, not our bug: printed as one line naming the path
USER_OS_ERRNOS = (
    errno.ENOSPC,
    errno.EDQUOT,
    errno.EACCES,
    errno.EPERM,
    errno.EROFS,
    errno.EISDIR,
    errno.ENOTDIR,
    errno.ELOOP,
    errno.ENOENT,
    errno.EEXIST,
    errno.ENAMETOOLONG,
)


class PointUVError(Exception):
    """Base of every expected failure the project raises; its message names the file and the problem."""


def exception_summary(e: BaseException) -> str:
    """ "TypeName: first line of the message" (or just the type name), for one-line reports of
    what a library raised on bad bytes."""
    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


def os_error_line(e: OSError) -> str:
    """One line for an OSError: "PATH: No space left on device (ENOSPC)"."""
    code = errno.errorcode.get(e.errno or 0, "")
    reason = e.strerror or str(e)
    where = e.filename2 if e.filename2 is not None else e.filename
    head = f"{os.fsdecode(where)}: " if where is not None else ""
    return f"{head}{reason}" + (f" ({code})" if code else "")


def is_user_os_error(e: BaseException) -> bool:
    return isinstance(e, OSError) and e.errno in USER_OS_ERRNOS


def path_problem(path: str | Path) -> str | None:
    """Why `path` cannot be read as a file, or None if it can: "file not found", "symbolic link
    loop (ELOOP)", "permission denied (EACCES)", "is a folder, not a file", ... (so a loop or a
    permission problem is not reported as a missing file). Written to follow "PATH: "."""
    path = Path(path)
    try:
        path.stat()
    except OSError as e:
        if e.errno == errno.ELOOP:
            return "symbolic link loop (ELOOP)"
        if e.errno == errno.ENOENT:
            return "dangling symbolic link (its target does not exist)" if path.is_symlink() else "file not found"
        if e.errno == errno.EACCES:
            return "permission denied (EACCES)"
        if e.errno == errno.ENOTDIR:
            return "a parent is not a folder (ENOTDIR)"
        return e.strerror or str(e)
    if path.is_dir():
        return "is a folder, not a file"
    return None
