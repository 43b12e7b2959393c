"""The evaluation cache deletes exactly what it wrote: entries at the path their key gives that hold
their key, marked folders they leave empty, never anything through a link, never a user's file or
folder, whatever its name."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from pointuv.cache_store import (
    CACHE_KEY,
    FOLDER_MARK,
    cache_entries,
    cache_size,
    clean_cache,
    entry_path,
    has_entry,
    load_entry,
    save_entry,
)
from pointuv.io import content_hash

KEYS = [content_hash(i, None) for i in range(3)]


def _filled(root: Path) -> list[Path]:
    """One entry per area (and a second feature entry), as the cache writes them."""
    paths = [save_entry(root, "features", KEYS[0], {"features": np.ones((2, 4), np.float32)})]
    paths.append(save_entry(root, "features", KEYS[1], {"features": np.zeros((2, 4), np.float32)}))
    paths.append(save_entry(root, "real", KEYS[2], {"mu": np.zeros(3)}))
    paths.append(save_entry(root, "gbuffer", KEYS[0], {"counts": np.arange(2)}))
    return paths


def test_entries_round_trip_at_the_path_of_their_key(tmp_path):
    paths = _filled(tmp_path)
    assert paths[0] == tmp_path / "features" / KEYS[0][:2] / f"{KEYS[0]}.npz"
    assert paths[2] == tmp_path / "real" / f"{KEYS[2]}.npz"
    got = load_entry(tmp_path, "features", KEYS[0], ("features",))
    assert got is not None and np.array_equal(got["features"], np.ones((2, 4))) and CACHE_KEY not in got
    assert has_entry(tmp_path, "real", KEYS[2]) and not has_entry(tmp_path, "real", KEYS[0])
    assert (tmp_path / "features" / FOLDER_MARK).is_file() and (paths[0].parent / FOLDER_MARK).is_file()
    assert sorted(cache_entries(tmp_path)[0]) == sorted(paths) and cache_entries(tmp_path)[1] == []
    assert cache_size(tmp_path) == sum(p.stat().st_size for p in paths)


def test_an_entry_holding_another_key_is_a_miss_and_not_ours(tmp_path):
    path = entry_path(tmp_path, "real", KEYS[1])
    save_entry(tmp_path, "real", KEYS[0], {"mu": np.zeros(3)})
    os.replace(entry_path(tmp_path, "real", KEYS[0]), path)  # a copy under another key's name
    assert load_entry(tmp_path, "real", KEYS[1], ("mu",)) is None and not has_entry(tmp_path, "real", KEYS[1])
    assert cache_entries(tmp_path) == ([], [path])


def test_clean_deletes_its_entries_and_its_emptied_folders_only(tmp_path):
    _filled(tmp_path)
    n, freed, kept = clean_cache(tmp_path)
    assert n == 4 and freed > 0 and kept == []
    assert sorted(os.listdir(tmp_path)) == []  # every folder was the cache's own


def test_clean_never_follows_a_linked_area_out_of_the_root(tmp_path):
    """`ln -s ../user DIR/features`: the user's hex-named files and folders stay."""
    user, cache = tmp_path / "user", tmp_path / "cache"
    _filled(user)  # files that are even valid entries, in the user's folder
    (user / "features" / "sub").mkdir()
    (user / "features" / "empty").mkdir()
    before = sorted(p.relative_to(user) for p in user.rglob("*"))
    cache.mkdir()
    (cache / "features").symlink_to(user / "features")
    n, _, kept = clean_cache(cache)
    assert n == 0 and kept == [cache / "features"]
    assert sorted(p.relative_to(user) for p in user.rglob("*")) == before


def test_clean_never_follows_a_linked_fan_out_folder_or_entry(tmp_path):
    user, cache = tmp_path / "user", tmp_path / "cache"
    paths = _filled(cache)
    _filled(user)
    link_dir = cache / "gbuffer" / KEYS[1][:2]
    link_dir.symlink_to(user / "gbuffer" / KEYS[0][:2])
    link_file = cache / "real" / f"{KEYS[0]}.npz"
    link_file.symlink_to(user / "real" / f"{KEYS[2]}.npz")
    n, _, kept = clean_cache(cache)
    assert n == len(paths) and sorted(kept) == sorted([link_dir, link_file])
    assert len(list(user.rglob("*.npz"))) == 4


@pytest.mark.parametrize(
    "where",
    [
        "features/ab/{key}.npz",  # a fan-out folder pointuv would not use for that key
        "features/{key}.npz",  # flat where pointuv fans out
        "real/mine/{key}.npz",  # nested where pointuv writes flat
        "features/{p}/{key}.npy",  # an earlier layout's suffix
        "real/{key}.npz",  # the right path, but not an entry (no key inside)
    ],
)
def test_clean_keeps_hex_named_files_pointuv_would_not_write_there(where, tmp_path):
    key = KEYS[1] if not KEYS[1].startswith("ab") else KEYS[2]
    path = tmp_path / where.format(key=key, p=key[:2])
    path.parent.mkdir(parents=True)
    np.savez(path, x=np.zeros(2)) if path.suffix == ".npz" else np.save(path, np.zeros(2))
    if where == "features/{p}/{key}.npy":
        path = path.with_suffix(".npy")
    assert clean_cache(tmp_path)[:2] == (0, 0) and path.is_file()


def test_clean_keeps_the_users_empty_folders_and_files_beside_entries(tmp_path):
    paths = _filled(tmp_path)
    mine = [tmp_path / "features" / "notes.txt", paths[0].parent / "notes.txt"]
    for f in mine:
        f.write_text("mine")
    empty = [tmp_path / "gbuffer" / "cd", tmp_path / "real" / "empty"]
    for d in empty:
        d.mkdir()
    n, _, kept = clean_cache(tmp_path)
    assert n == 4 and sorted(kept) == sorted(mine + empty)
    assert all(f.read_text() == "mine" for f in mine) and all(d.is_dir() for d in empty)
    assert paths[0].parent.is_dir() and not paths[1].parent.exists()  # the folder holding a note stays


def test_a_killed_writers_temporary_is_cleaned_a_live_ones_is_not(tmp_path):
    from pointuv.io import _host

    path = save_entry(tmp_path, "real", KEYS[0], {"mu": np.zeros(1)})
    dead = path.parent / f".{KEYS[0]}.{_host()}-{2**22 + 7}.abcdefgh.tmp.npz"
    live = path.parent / f".{KEYS[0]}.{_host()}-{os.getpid()}.abcdefgh.tmp.npz"
    dead.write_bytes(b"half")
    live.write_bytes(b"half")
    n, _, kept = clean_cache(tmp_path)
    assert n == 2 and kept == [live] and not dead.exists()


def test_an_absent_root_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="cache folder not found"):
        clean_cache(tmp_path / "absent")
    assert cache_size(tmp_path / "absent") == 0


def test_an_entry_moved_off_the_path_of_its_key_is_kept(tmp_path):
    """A valid entry (it holds its key) under another fan-out folder or nested in a flat area is
    not where pointuv would look for it: kept, not deleted."""
    key = KEYS[0]
    a = save_entry(tmp_path, "features", key, {"features": np.zeros((1, 2), np.float32)})
    b = save_entry(tmp_path, "real", key, {"mu": np.zeros(1)})
    wrong = tmp_path / "features" / ("00" if key[:2] != "00" else "01") / a.name
    nested = tmp_path / "real" / "sub" / b.name
    wrong.parent.mkdir()
    nested.parent.mkdir()
    os.replace(a, wrong)
    os.replace(b, nested)
    n, _, kept = clean_cache(tmp_path)
    assert n == 0 and wrong.is_file() and nested.is_file() and wrong in kept
