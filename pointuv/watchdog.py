"""Workers that die with their run: the pool initialiser `die_with_parent` and `process_alive`.

On Linux the kernel sends the worker SIGKILL when its parent dies (`prctl(PR_SET_PDEATHSIG)`),
and on any platform a watchdog thread ends the worker once the run's main process is gone, so
no orphan keeps writing into the output folder or races a rerun (`docs/outputs.md`).

This module imports the standard library only: a spawned worker imports its initialiser's
module before it runs it, and until `die_with_parent` has run nothing ends the worker if the
run is killed, so that import must take milliseconds, not the seconds of numpy or torch.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time
from pathlib import Path

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
WATCHDOG_INTERVAL_S = 0.5


def process_alive(pid: int) -> bool:
    """True if process `pid` exists and is not a zombie (a killed parent not yet reaped)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True  # no /proc: existence is all we can tell
    return stat.rsplit(")", 1)[-1].split()[0] not in ("Z", "X")


def die_with_parent(parent_pid: int | None = None, interval: float = WATCHDOG_INTERVAL_S) -> None:
    """Worker initialiser: end this process as soon as its run's main process dies.

    Args:
        parent_pid: the run's main process (pass `os.getpid()` from it through `initargs`; with
            forkserver / spawn pools the worker's own parent is a helper process). None = the
            worker's parent.
        interval: seconds between watchdog checks.

    Two mechanisms, so that a `kill -9` of the main process never leaves workers behind: on
    Linux, `prctl(PR_SET_PDEATHSIG, SIGKILL)` (the kernel kills the worker when its parent, the
    main process or the forkserver that exits with it, dies); everywhere, a daemon thread that
    exits the worker once its parent changed or `parent_pid` is gone.
    """
    ppid = os.getppid()
    watched = parent_pid if parent_pid is not None else ppid
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    if not process_alive(watched):
        os._exit(1)  # the run died before the signal was armed

    def watch() -> None:
        while True:
            time.sleep(interval)
            if os.getppid() != ppid or not process_alive(watched):
                os._exit(1)

    threading.Thread(target=watch, name="pointuv-parent-watchdog", daemon=True).start()
