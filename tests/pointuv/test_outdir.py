"""Output-folder locks between processes, stale-lock takeover, and workers dying with their parent."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from pointuv.outdir import LOCK_FILE, OutputLockedError, output_lock
from pointuv.watchdog import process_alive
from tests.locations import REPO

ROOT = REPO


def _python(code: str, script: Path | None = None) -> subprocess.Popen:
    """Run `code` in a fresh interpreter (from a file when given: forkserver workers import it)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    if script is not None:
        script.write_text(textwrap.dedent(code))
    argv = [sys.executable, str(script)] if script is not None else [sys.executable, "-c", textwrap.dedent(code)]
    return subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(predicate, timeout: float = 20.0) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def test_second_run_on_a_locked_folder_fails_naming_the_holder(tmp_path):
    """Issue 13 item 5. Before: two runs on one --out both went on, the last writer won.
    After: the second fails at once with the holder's pid and command."""
    holder = _python(f"""
        from pointuv.outdir import output_lock
        import time
        with output_lock({str(tmp_path)!r}, "pointuv bench --out X --seed 0"):
            print("locked", flush=True)
            time.sleep(60)
    """)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(
            OutputLockedError,
            match=rf"{tmp_path}: in use by another pointuv run \(pid {holder.pid}\b.*"
            r"`pointuv bench --out X --seed 0`",
        ):
            with output_lock(tmp_path, "pointuv bench --out X --seed 1"):
                pass
        # a stale lock: the holder is killed -9; the kernel drops the flock, the next run takes over
        holder.send_signal(signal.SIGKILL)
        holder.wait(10)
        assert json.loads((tmp_path / LOCK_FILE).read_text())["pid"] == holder.pid
        with output_lock(tmp_path, "pointuv bench --out X --seed 1") as rec:
            assert rec["pid"] == os.getpid()
            assert rec["took_over"] == f"pid {holder.pid} (pointuv bench --out X --seed 0), no longer running"
            with output_lock(tmp_path, "nested") as inner:  # re-entrant in one process
                assert inner["pid"] == os.getpid()
        assert (tmp_path / LOCK_FILE).read_text() == ""  # released cleanly
    finally:
        holder.kill()
        holder.wait(10)


def test_pool_workers_die_with_a_killed_parent(tmp_path):
    """Issue 13 item 6. Before: kill -9 of the main process left its workers alive, writing into
    --out. After: prepare's worker initialiser (PR_SET_PDEATHSIG + parent watchdog) ends them."""
    work_dir = tmp_path / "pids"
    work_dir.mkdir()
    parent = _python(
        f"""
        import multiprocessing as mp, os, time
        from pointuv.data.prepare import _init_worker

        def work(i):
            open(os.path.join({str(work_dir)!r}, f"worker-{{os.getpid()}}"), "w").close()
            time.sleep(120)

        if __name__ == "__main__":
            ctx = mp.get_context("forkserver")
            with ctx.Pool(2, initializer=_init_worker, initargs=(os.getpid(),)) as pool:
                pool.map(work, range(2), chunksize=1)
    """,
        script=tmp_path / "parent.py",
    )
    try:
        assert _wait_for(lambda: len(list(work_dir.glob("worker-*"))) == 2, 60)
        pids = [int(p.name.split("-")[1]) for p in work_dir.glob("worker-*")]
        assert all(process_alive(p) for p in pids)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        t0 = time.monotonic()
        assert _wait_for(lambda: not any(process_alive(p) for p in pids), 5.0), "workers outlived their parent"
        assert time.monotonic() - t0 < 5.0
    finally:
        parent.kill()
        parent.wait(10)
        for p in work_dir.glob("worker-*"):
            pid = int(p.name.split("-")[1])
            if process_alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_watchdog_alone_ends_a_worker_whose_run_died(tmp_path):
    """The portable fallback: without the parent-death signal the watchdog thread still exits."""
    run = _python("import time; time.sleep(60)")
    worker = _python(f"""
        from pointuv.watchdog import die_with_parent
        import time
        die_with_parent({run.pid}, interval=0.1)
        print("armed", flush=True)
        time.sleep(60)
    """)
    try:
        assert worker.stdout.readline().strip() == "armed"
        run.send_signal(signal.SIGKILL)
        run.wait(10)
        assert worker.wait(5) == 1
    finally:
        for p in (run, worker):
            p.kill()
            p.wait(10)


def test_an_output_file_is_written_only_over_its_own_kind(tmp_path):
    from pointuv.outdir import OutputDirError, writable_file

    ours = lambda p: p.read_text().startswith("ours")  # noqa: E731
    new = tmp_path / "new.json"
    assert writable_file(new, ours) == new
    mine, own = tmp_path / "mine.json", tmp_path / "own.json"
    mine.write_text("my notes")
    own.write_text("ours, from an earlier run")
    assert writable_file(own, ours, flag="--json") == own
    with pytest.raises(OutputDirError, match=rf"^--json {mine}: file exists and is not one pointuv wrote.*--overwrite"):
        writable_file(mine, ours, flag="--json")
    assert writable_file(mine, ours, overwrite=True) == mine and mine.read_text() == "my notes"
    (tmp_path / "dir").mkdir()
    link = tmp_path / "link.json"
    link.symlink_to(own)
    for bad, why in ((tmp_path / "dir", "not a regular file"), (link, "symbolic link"), (mine / "x.json", "is a file")):
        with pytest.raises(OutputDirError, match=why):
            writable_file(bad, ours, overwrite=True)


def test_links_are_refused_with_the_link_named_and_the_way_out(tmp_path):
    from harness.evaluate_record import check_evaluation_output, features_folder
    from pointuv.outdir import OutputDirError, claim_output_dir, writable_file

    dangling = tmp_path / "results"
    dangling.symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    with pytest.raises(OutputDirError) as e:
        claim_output_dir(dangling, "bench")
    msg = str(e.value)
    assert msg.startswith(
        f"{dangling}: output path is a symbolic link to {tmp_path / 'elsewhere'}, which does not exist"
    )
    assert "create that folder, or remove the link" in msg
    (tmp_path / "elsewhere").mkdir()  # the way out it names: the link's folder now exists
    assert claim_output_dir(dangling, "bench") == dangling and (tmp_path / "elsewhere" / ".pointuv-output").is_file()

    target = tmp_path / "scored.json"
    target.write_text("{}")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    with pytest.raises(OutputDirError) as e:
        writable_file(link, lambda p: True, flag="--json")
    assert str(e.value) == (
        f"--json {link}: is a symbolic link (to {target}); pointuv never writes through a link: "
        f"give the file it points to, {target.resolve()}, as --json to replace that file, or a new file name"
    )
    assert writable_file(target.resolve(), lambda p: True, flag="--json") == target.resolve()

    scored = tmp_path / "new.json"
    rows = features_folder(scored)
    rows.symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    with pytest.raises(
        OutputDirError, match=rf"the folder for its feature rows, {rows}, is a symbolic link .*remove the link"
    ):
        check_evaluation_output(scored)
    rows.unlink()
    assert check_evaluation_output(scored) == scored
