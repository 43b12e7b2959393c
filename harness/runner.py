"""The bench's stage runner: run each named stage once per input hash, resumably.

A run folder holds, per stage::

    .stages/<stage>.json     the marker: {stage, kind, input_hash, seconds, finished, result[, wall]}
    bench.log                one line per stage event, UTC timestamps

`input_hash` is `pointuv.io.content_hash` of the stage's inputs (config section, upstream
hashes, checkpoint checksums). A stage whose marker has the same hash is skipped and its
recorded result returned; one with another hash runs again (after its `on_stale` clean-up).
`StageRunner.record` is the only writer of markers.

A marker also vouches for the files the stage wrote (`StageJob.outputs`): it records
`pointuv.io.file_record` (size, sha1) of each under `files`, and a resumed run checks them
(`pointuv.io.file_matches`) before it trusts the marker. A stage whose files changed (a
truncated checkpoint, a damaged sample PNG) or whose `valid` check fails (a `metrics.json` that
does not parse) is redone, after the files that no longer match are removed (they are listed
in our marker, so they are ours). Folders a stage fills item by item are guarded by
`fresh_folder`: a folder of the same fingerprint left by a killed run keeps its (atomically
written) items, so the stage continues with the missing ones.

The run folder itself is claimed and locked by `bench_folder` (`pointuv.outdir`): it must be
new, empty or ours (a folder from before ownership markers is recognised by its `.stages/`),
and a second run on it fails at once naming the holder (docs/outputs.md).

A stage whose work splits by shape id carries a `ShardedWork`: run whole here, or spread over
torchrun ranks by `harness.shards.ShardedRunner`.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import datetime as _dt
import json
import multiprocessing as mp
import os
import shutil
import sys
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import torch
from tqdm.auto import tqdm

from pointuv.errors import PointUVError
from pointuv.io import atomic_write_json, atomic_write_text, content_hash, file_matches, file_record, read_json
from pointuv.outdir import claim_output_dir, json_has_fields, output_lock
from pointuv.watchdog import die_with_parent

STAGES_DIR = ".stages"
# the folders a run writes (`harness.bench`): each must be a real folder of the run, not a link
# (cache/ may be a link: it is content-addressed and only ever added to)
RUN_FOLDERS = (STAGES_DIR, "toyset", "data", "train", "samples", "renders", "features", "artifacts", "report")
FINGERPRINT_FILE = ".fingerprint.json"


class BenchError(PointUVError, ValueError):
    """The benchmark cannot run or continue (names the stage and the file)."""


def utc_now() -> str:
    """Now as ISO 8601 UTC to the second, e.g. 2026-01-31T12:00:00Z."""
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def safe_name(name: str) -> str:
    """A stage or sample-set name as a file name (`pointuv@t_c=0.2` -> `pointuv_at_t_c-0.2`)."""
    return name.replace("/", "_").replace("@", "_at_").replace("=", "-")


@dataclass
class StageTime:
    name: str
    kind: str  # toyset, prepare, train, sample, render, features, ...
    seconds: float
    status: str  # "ran" | "cached"
    wall: float | None = None  # share of the wall clock (stages run in parallel share it)

    @property
    def wall_share(self) -> float:
        return self.seconds if self.wall is None else self.wall


@dataclass
class ShardedWork:
    """A stage's work split by shape id: `prepare()` once, `shard(ids)` on any subset of
    `ids` (each id's output independent of the others), `combine(parts)` of the shards'
    results (in any order) into the stage's JSON-ready result.

    `run()` is the whole stage in one process. Callables must be picklable for worker
    processes (`functools.partial` of module-level functions over frozen jobs).
    """

    ids: tuple[str, ...]
    shard: Callable[[list[str]], Any]
    combine: Callable[[list[Any]], Any]
    prepare: Callable[[], None] | None = None

    def run(self) -> Any:
        if self.prepare is not None:
            self.prepare()
        return self.combine([self.shard(list(self.ids))])


@dataclass
class StageJob:
    """A stage for `StageRunner.run_all`: `fn()` computes its JSON-ready result.

    With several worker processes `fn` must be picklable: a module-level function, or a
    `functools.partial` of one over a frozen job (`harness.tasks`).

    Attributes:
        outputs: result -> the files the stage wrote (under the run folder) that its marker
            vouches for; they are checked on resume (called in this process, never pickled).
        valid: an extra check on resume (e.g. a file the run rewrites later still parses);
            False redoes the stage.
    """

    name: str
    kind: str
    inputs: Any
    fn: Callable[[], Any]
    on_stale: Callable[[], None] | None = None
    shard: ShardedWork | None = None  # set when the work splits by shape id (fn = shard.run)
    outputs: Callable[[Any], Sequence[Path]] | None = None
    valid: Callable[[], bool] | None = None


def _timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    t0 = time.perf_counter()
    return fn(), time.perf_counter() - t0


def worker_threads(workers: int) -> int:
    """Torch threads of each of `workers` stage processes: an equal share of the CPU cores."""
    return max(1, (os.cpu_count() or 1) // max(1, workers))


@contextlib.contextmanager
def _torch_threads(n: int | None):
    """Run the block with `n` torch threads (None: as they are), restoring the count after."""
    before = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


# A stage worker's initialiser: a worker outliving a `kill -9` of the run would keep writing into
# --out and race a rerun. It lives in pointuv.watchdog, which imports the standard library only: a
# spawned worker imports the initialiser's module before it can run it, and until `die_with_parent`
# ran nothing ends the worker with its run (importing numpy or torch takes seconds on a loaded machine).
WORKER_INIT = die_with_parent


def _in_worker(fn: Callable[[], Any], threads: int) -> tuple[Any, float]:
    """`_timed(fn)` in a stage worker, with its share of the torch threads."""
    torch.set_num_threads(threads)
    return _timed(fn)


class StageRunner:
    """Runs named stages once per input hash; records markers, times and a text log."""

    def __init__(self, root: Path, quiet: bool = False, progress: bool = False):
        self.root = Path(root)
        self.times: list[StageTime] = []
        self.quiet = quiet
        self.progress = progress
        self._log: list[str] = []
        log = self.root / "bench.log"
        if log.is_file():
            self._log = log.read_text().splitlines()

    @property
    def is_main(self) -> bool:
        """Whether this process writes the run's shared files (always, outside torchrun)."""
        return True

    def marker(self, name: str) -> Path:
        return self.root / STAGES_DIR / f"{safe_name(name)}.json"

    def read(self, name: str) -> dict | None:
        """The stage's marker, or None when absent or unreadable (then the stage runs again)."""
        p = self.marker(name)
        if not p.is_file():
            return None
        try:
            return read_json(p)
        except ValueError:
            return None

    def log(self, line: str) -> None:
        self._log.append(f"{utc_now()} {line}")
        atomic_write_text(self.root / "bench.log", "\n".join(self._log) + "\n")
        if not self.quiet:
            tqdm.write(f"bench: {line}", file=sys.stderr)

    def run(
        self,
        name: str,
        kind: str,
        inputs: Any,
        fn: Callable[[], Any],
        on_stale: Callable[[], None] | None = None,
        shard: ShardedWork | None = None,
        outputs: Callable[[Any], Sequence[Path]] | None = None,
        valid: Callable[[], bool] | None = None,
    ) -> Any:
        """Run `fn()` in this process unless a marker with the same input hash exists (and the
        files it vouches for are intact); return its result.

        `on_stale` runs first when a marker exists with another input hash (e.g. to remove
        the outputs of an earlier configuration). `shard`: the same work split by shape id
        (`fn` is then `shard.run`). `outputs`, `valid`: see `StageJob`.
        """
        return self.run_all([StageJob(name, kind, inputs, fn, on_stale, shard, outputs, valid)])[name]

    def run_all(self, jobs: Sequence[StageJob], workers: int = 1) -> dict[str, Any]:
        """Run independent stages, in `workers` processes when > 1 (each with its share of the
        CPU threads); markers are written here as each finishes. Returns name -> result."""
        results: dict[str, Any] = {}
        todo = []
        for j in jobs:
            old = self.read(j.name)
            same = old is not None and old.get("input_hash") == content_hash(j.inputs)
            if same and self._intact(j, old):
                self.times.append(StageTime(j.name, j.kind, float(old.get("seconds", 0.0)), "cached", old.get("wall")))
                results[j.name] = old.get("result")
                continue
            if old is not None and not same and j.on_stale is not None:
                self.log(f"{j.name}: inputs changed since the last run; redoing it")
                j.on_stale()
            todo.append(j)
        if workers <= 1 or len(todo) <= 1:
            # a stage redone alone runs here with the threads a worker would have had: CPU
            # reductions depend on the thread count, and a redone seeded stage gives the same bytes
            with _torch_threads(worker_threads(workers) if workers > 1 else None):
                for j in todo:
                    self.log(f"{j.name}: start")
                    results[j.name] = self.record(j, *_timed(j.fn))
            return results
        self._run_parallel(todo, workers, results)
        return results

    def _intact(self, j: StageJob, marker: dict) -> bool:
        """True if the files `marker` vouches for are unchanged and `j.valid` holds; otherwise
        the files that no longer match are removed (ours: our marker lists them), so the stage
        redoes them, and False is returned."""
        files = marker.get("files") or {}
        bad = [
            rel
            for rel, rec in sorted(files.items())
            if not (isinstance(rec, dict) and file_matches(self.root / rel, rec))
        ]
        invalid = j.valid is not None and not j.valid()
        if not bad and not invalid:
            return True
        why = (
            f"{len(bad)} file(s) it wrote changed or are missing ({', '.join(bad[:3])}"
            f"{', ...' if len(bad) > 3 else ''})"
            if bad
            else "its output does not read back"
        )
        self.log(f"{j.name}: {why}; redoing it")
        root = self.root.resolve()
        for rel in bad:
            p = (self.root / rel).resolve()
            if p.is_relative_to(root) and p != root:  # a marker never makes us delete outside the run
                p.unlink(missing_ok=True)
        return False

    def _run_parallel(self, todo: Sequence[StageJob], workers: int, results: dict[str, Any]) -> None:
        t_wall = time.perf_counter()
        threads = worker_threads(workers)
        bar = tqdm(
            total=len(todo),
            desc=f"{todo[0].kind} ({workers} processes)",
            unit="stage",
            disable=not self.progress,
            dynamic_ncols=True,
            leave=False,
        )
        with cf.ProcessPoolExecutor(
            workers, mp_context=mp.get_context("spawn"), initializer=WORKER_INIT, initargs=(os.getpid(),)
        ) as pool:
            futures = {}
            for j in todo:
                self.log(f"{j.name}: queued for a worker process")
                futures[pool.submit(_in_worker, j.fn, threads)] = j
            for f in cf.as_completed(futures):
                results[futures[f].name] = self.record(futures[f], *f.result())
                bar.update(1)
        bar.close()
        # split the batch's wall clock over its stages in proportion to their own times
        wall = time.perf_counter() - t_wall
        ran = self.times[-len(todo) :]
        total = sum(t.seconds for t in ran) or 1.0
        for t in ran:
            t.wall = round(wall * t.seconds / total, 3)
            marker = read_json(self.marker(t.name))
            atomic_write_json(self.marker(t.name), {**marker, "wall": round(t.wall, 3)})

    def record(self, j: StageJob, result: Any, seconds: float) -> Any:
        """Write the stage's marker (the one place markers are written) and its time; return `result`."""
        marker = {
            "stage": j.name,
            "kind": j.kind,
            "input_hash": content_hash(j.inputs),
            "seconds": round(seconds, 3),
            "finished": utc_now(),
            "result": result,
        }
        if j.outputs is not None:
            marker["files"] = {self._relative(p): file_record(p) for p in j.outputs(result)}
        atomic_write_json(self.marker(j.name), marker)
        self.times.append(StageTime(j.name, j.kind, round(seconds, 3), "ran"))
        self.log(f"{j.name}: done in {seconds:.1f} s")
        return result

    def _relative(self, p: Path) -> str:
        p = Path(p)
        try:
            return str((p if p.is_absolute() else self.root / p).resolve().relative_to(self.root.resolve()))
        except ValueError:
            raise BenchError(f"{p}: a stage output outside the run folder {self.root}") from None

    def summary(self) -> str:
        """Time per stage (and per kind), as printed at the end of a run."""
        lines = [f"{'stage':<44} {'seconds':>9}  status"]
        lines += [f"{t.name:<44} {t.seconds:>9.1f}  {t.status}" for t in self.times]
        lines.append("-" * 62)
        lines.append(f"{'kind':<30} {'stage seconds':>13} {'wall':>9}")
        seconds: dict[str, float] = OrderedDict()
        for t in self.times:
            seconds[t.kind] = seconds.get(t.kind, 0.0) + t.seconds
        wall = self.by_kind()
        lines += [f"{k:<30} {v:>13.1f} {wall[k]:>9.1f}" for k, v in seconds.items()]
        lines.append(
            f"{'total (as originally measured)':<30} {sum(seconds.values()):>13.1f} {sum(wall.values()):>9.1f}"
        )
        return "\n".join(lines)

    def by_kind(self) -> dict[str, float]:
        """Wall-clock seconds per stage kind, as measured when each stage ran (stages run in
        parallel worker processes count their share of the wall clock)."""
        out: dict[str, float] = OrderedDict()
        for t in self.times:
            out[t.kind] = out.get(t.kind, 0.0) + t.wall_share
        return {k: round(v, 3) for k, v in out.items()}


def inside_run(path: Path, root: Path) -> Path:
    """`path` resolved, when it lies inside the run folder `root` with no symbolic link on the
    way from `root` to it: what may be written or deleted. Nothing is touched.

    Raises:
        BenchError: `path` is not under `root`, or a link on the way would lead elsewhere.
    """
    path, root = Path(path), Path(root)
    try:
        rel = path.absolute().relative_to(root.absolute())
    except ValueError:
        raise BenchError(f"{path}: outside the run folder {root}; not touched") from None
    cur = root.resolve()
    for i, part in enumerate(rel.parts):
        cur = cur / part
        if cur.is_symlink():
            raise BenchError(
                f"{root.joinpath(*rel.parts[: i + 1])}: is a symbolic link; pointuv never writes or deletes "
                "through a link in its run folder; remove the link or give another --out"
            )
    return cur


def remove_tree(path: Path, root: Path) -> None:
    """Delete the folder `path` of the run folder `root` (absent: nothing to do), after
    `inside_run` proved it is inside `root` and reached without a link (never followed out)."""
    target = inside_run(path, root)
    if target == root.resolve():
        raise BenchError(f"{path}: is the run folder itself; not deleted")
    if target.is_dir():
        shutil.rmtree(target)
    elif target.exists():
        target.unlink()


def fresh_folder(folder: Path, fingerprint: dict, root: Path | None = None) -> None:
    """Make `folder` hold outputs of `fingerprint`: keep it if it already does, else empty it.

    Items inside are written atomically, so a folder of the same fingerprint left by a killed
    run holds only complete items and the stage continues with the missing ones. Only a folder
    we wrote (its `.fingerprint.json`, written atomically, parses) is emptied, and only when it
    is reached from the run folder `root` without a symbolic link (`inside_run`; default the
    folder's grandparent, as for RUN/samples/<set> and RUN/renders/<set>).

    Raises:
        BenchError: `folder` is a file, a link or behind one, or a non-empty folder without a
            readable fingerprint (not ours: nothing in it is touched).
    """
    folder = Path(folder)
    inside_run(folder, folder.parent.parent if root is None else root)
    fp = folder / FINGERPRINT_FILE
    if folder.exists() and not folder.is_dir():
        raise BenchError(f"{folder}: exists and is not a folder; remove it or give another --out")
    if folder.is_dir():
        try:
            old = read_json(fp)
        except (OSError, ValueError):
            if any(folder.iterdir()):
                raise BenchError(
                    f"{folder}: folder holds files pointuv did not write (no readable {FINGERPRINT_FILE}); "
                    "refusing to delete them; move them away or give another --out"
                ) from None
            old = None
        if old is not None and old != json.loads(json.dumps(fingerprint, default=str)):
            remove_tree(folder, folder.parent.parent if root is None else root)
    folder.mkdir(parents=True, exist_ok=True)
    if not fp.is_file():
        atomic_write_text(fp, json.dumps(fingerprint, sort_keys=True, default=str))


# --------------------------------------------------------------------------- the run folder


def claim_run_folder(out: Path) -> Path:
    """`out` as a bench run folder of ours (created if absent), or an `OutputDirError`: a
    non-empty folder pointuv did not write is refused untouched. A run folder an earlier version
    wrote (no ownership marker) is adopted when its `.stages/` holds one of our stage markers
    (their stage, kind and input_hash fields), not for a folder of that name alone."""
    out = claim_output_dir(out, "bench", legacy=_is_legacy_run)
    for name in RUN_FOLDERS:
        if (out / name).is_symlink():
            raise BenchError(
                f"{out / name}: is a symbolic link; pointuv writes and deletes its stage outputs only "
                "inside the run folder, never through a link; remove the link or give another --out"
            )
    return out


def _is_legacy_run(d: Path) -> bool:
    stages = d / STAGES_DIR
    return (
        stages.is_dir()
        and not stages.is_symlink()
        and any(json_has_fields(p, ("stage", "kind", "input_hash")) for p in sorted(stages.glob("*.json"))[:50])
    )


@contextlib.contextmanager
def bench_folder(out: Path, command: str | None = None, log=None):
    """Claim `out` and hold its exclusive lock for the block (`pointuv.outdir.output_lock`).

    `command` is what a second run is told holds the folder (default: this process's argv);
    `log(line)` hears of a stale lock from a dead run that was taken over.

    Raises:
        OutputDirError: `out` is not ours; OutputLockedError: another live run holds it.
    """
    claim_run_folder(out)
    with output_lock(out, command or " ".join(sys.argv)) as held:
        if held.get("took_over") and log is not None:
            log(f"took over the lock of {held['took_over']}")
        yield held


def files_under(folder: Path) -> list[Path]:
    """Every file a folder-filling stage wrote (what its marker vouches for)."""
    return sorted(p for p in Path(folder).rglob("*") if p.is_file())
