"""Atomic writes never leave partial files; alpha is composited onto white."""

import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pointuv.io import atomic_path, atomic_write_json, load_rgb, save_png, sha1_array


def test_atomic_path_keeps_old_file_on_failure(tmp_path):
    target = tmp_path / "x.json"
    atomic_write_json(target, {"a": 1})
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert target.read_text().strip().startswith("{") and '"a": 1' in target.read_text()
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]


def test_png_roundtrip_and_alpha_composite(tmp_path):
    img = np.linspace(0, 1, 4 * 5 * 3).reshape(4, 5, 3)
    save_png(tmp_path / "a.png", img)
    back, had_alpha = load_rgb(tmp_path / "a.png")
    assert not had_alpha and np.array_equal(back, np.rint(img * 255).astype(np.uint8))
    rgba = np.zeros((2, 2, 4), np.uint8)
    rgba[..., 0] = 255
    rgba[..., 3] = [[0, 255], [128, 255]]
    Image.fromarray(rgba, "RGBA").save(tmp_path / "b.png")
    rgb, had_alpha = load_rgb(tmp_path / "b.png")
    assert had_alpha
    assert rgb[0, 0].tolist() == [255, 255, 255]  # fully transparent -> white
    assert rgb[0, 1].tolist() == [255, 0, 0]
    assert rgb[1, 0].tolist() == [255, 127, 127]  # half alpha: 0.5 red + 0.5 white


def test_array_hash_sees_dtype_and_shape():
    a = np.zeros((2, 3), np.float32)
    assert sha1_array(a) != sha1_array(a.reshape(3, 2))
    assert sha1_array(a) != sha1_array(a.astype(np.float64))
    assert sha1_array(a) == sha1_array(a.copy())


def test_damaged_npz_caches_read_as_absent(tmp_path):
    """Issue 13 item 7: a truncated cache gave a BadZipFile traceback; it reads as None (recompute)."""
    from pointuv.io import atomic_save_npz, load_npz_or_none

    good = atomic_save_npz(tmp_path / "f.npz", features=np.arange(4000, dtype=np.float32).reshape(2, -1))
    assert np.array_equal(load_npz_or_none(good, ("features",))["features"][1, :3], [2000, 2001, 2002])
    data = good.read_bytes()
    for n in (0, 10, len(data) // 2, len(data) - 1):
        (tmp_path / "t.npz").write_bytes(data[:n])
        assert load_npz_or_none(tmp_path / "t.npz") is None
    (tmp_path / "flip.npz").write_bytes(data[:200] + bytes(b ^ 0xFF for b in data[200:400]) + data[400:])
    assert load_npz_or_none(tmp_path / "flip.npz") is None
    assert load_npz_or_none(good, ("features", "groups")) is None
    assert load_npz_or_none(tmp_path / "absent.npz") is None


def test_file_records_catch_truncation_and_changes(tmp_path):
    """Issue 13 item 8: what a marker vouches for (size and checksum) is verifiable."""
    from pointuv.io import file_matches, file_record

    p = tmp_path / "checkpoint.pt"
    p.write_bytes(b"x" * 1000)
    rec = file_record(p)
    assert rec["size"] == 1000 and file_matches(p, rec)
    p.write_bytes(b"x" * 999)
    assert not file_matches(p, rec)
    p.write_bytes(b"y" + b"x" * 999)  # same size, other content
    assert not file_matches(p, rec)
    assert not file_matches(tmp_path / "gone.pt", rec)


def _dead_pid() -> int:
    """The id of a process that has exited (and been reaped)."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_a_write_removes_the_temporaries_a_killed_write_of_the_same_file_left(tmp_path):
    """A process killed between creating its temporary file and the rename leaves
    ".0.<host>-<pid>.<random>.tmp.png"; the next successful write of 0.png removes it, and
    nothing else: not another file's, not a live writer's, not another host's."""
    import tempfile

    from pointuv.io import _host, atomic_write_bytes, stale_temporaries

    host = _host()
    fd, left = tempfile.mkstemp(prefix=f".0.{host}-{_dead_pid()}.", suffix=".tmp.png", dir=tmp_path)
    os.close(fd)
    others = [
        tmp_path / ".0.not-ours.tmp.png",
        tmp_path / f".1.{host}-{_dead_pid()}.abcd1234.tmp.png",
        tmp_path / f".0.{host}-{_dead_pid()}.abcd1234.tmp.npz",
        tmp_path / "0.png.bak",
        tmp_path / f".00.{host}-{_dead_pid()}.abcd1234.tmp.png",
        tmp_path / f".0.{host}-{os.getppid()}.abcd1234.tmp.png",  # a live process writing 0.png
        tmp_path / f".0.{'0' * 8 if host != '0' * 8 else '1' * 8}-{_dead_pid()}.abcd1234.tmp.png",  # another host
    ]
    for p in others:
        p.write_bytes(b"not ours to delete")
    assert stale_temporaries(tmp_path / "0.png") == [Path(left)]
    atomic_write_bytes(tmp_path / "0.png", b"png")
    assert (tmp_path / "0.png").read_bytes() == b"png" and not Path(left).exists()
    assert all(p.read_bytes() == b"not ours to delete" for p in others)
    assert stale_temporaries(tmp_path / "0.png") == []


def _write_many(path: str, tag: bytes, n: int) -> None:
    from pointuv.io import atomic_write_bytes

    for _ in range(n):
        atomic_write_bytes(path, tag * 1000)


def test_processes_writing_the_same_file_at_once_do_not_break_each_other(tmp_path):
    """Two processes (the ranks of a torchrun job) rewriting one file: no write fails on a
    temporary file the other removed, the file always holds one whole write, nothing is left."""
    import multiprocessing

    target = tmp_path / "index.json"
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_write_many, args=(str(target), tag, 300)) for tag in (b"a", b"b")]
    for proc in procs:
        proc.start()
    for proc in procs:
        proc.join(120)
    assert [proc.exitcode for proc in procs] == [0, 0]
    assert target.read_bytes() in (b"a" * 1000, b"b" * 1000)
    assert [p.name for p in tmp_path.iterdir()] == ["index.json"]


def test_read_json_bounds_depth_size_and_encoding(tmp_path):
    from pointuv.io import MAX_JSON_DEPTH, JSONFileError, json_depth, read_json

    f = tmp_path / "x.json"
    f.write_text("[" * MAX_JSON_DEPTH + "]" * MAX_JSON_DEPTH)
    assert json_depth(read_json(f)) == MAX_JSON_DEPTH
    f.write_text("[" * (MAX_JSON_DEPTH + 1) + "]" * (MAX_JSON_DEPTH + 1))
    with pytest.raises(JSONFileError, match=rf"^{f}: JSON nested more than {MAX_JSON_DEPTH} levels deep"):
        read_json(f)
    f.write_text("[" * 200_000)  # deeper than the parser's recursion
    with pytest.raises(JSONFileError, match=rf"^{f}: JSON nested more than"):
        read_json(f)
    f.write_bytes(b'{"a": "\xff"}')
    with pytest.raises(JSONFileError, match=rf"^{f}: not UTF-8 text \(byte 0xff at offset 7\)"):
        read_json(f)
    f.write_text('{"a": 1,}')
    with pytest.raises(JSONFileError, match=rf"^{f}: not valid JSON \(line 1, column 9: "):
        read_json(f)
    f.write_text('{"a": [1, 2]}')
    with pytest.raises(JSONFileError, match=rf"^{f}: more than 8 bytes"):
        read_json(f, max_bytes=8)
    assert read_json(f) == {"a": [1, 2]} and json_depth({"a": [1, {"b": []}]}) == 4
    with pytest.raises(FileNotFoundError):
        read_json(tmp_path / "absent.json")
