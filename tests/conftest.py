"""Shared test set-up: small thread pools (the suite runs on 2 cores) and offscreen GL."""

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

torch.set_num_threads(1)


import pytest  # noqa: E402


def pytest_collection_modifyitems(config, items):
    """Files holding `slow` tests first, those with the most first; otherwise collection order,
    and every file's own order kept. `make test` runs the files on two pytest-xdist workers a
    file at a time in this order (`--dist loadfile --no-loadscope-reorder`), so the long
    end-to-end files start together instead of ending the suite on one worker while the other
    waits."""
    slow: dict = {}
    first: dict = {}
    for i, item in enumerate(items):
        first.setdefault(item.path, i)
        slow[item.path] = slow.get(item.path, 0) + (item.get_closest_marker("slow") is not None)
    items.sort(key=lambda item: (-slow[item.path], first[item.path]))


@pytest.fixture(scope="session")
def toy_prepared(tmp_path_factory):
    """A tiny prepared toy set shared by the whole session: 3 chairs + 3 tables at R = 32,
    K = 64, 2 style labels, 4 train / 2 test shapes (a few seconds to build).

    Returns:
        (PreparedDataset, Config) — the config the shapes were prepared with.
    """
    from tests.shape_fixtures import tiny_toyset

    return tiny_toyset(tmp_path_factory.mktemp("toy_prepared"), test_fraction=0.34)
