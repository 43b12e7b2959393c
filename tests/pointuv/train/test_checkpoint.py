"""Checkpoints: exact round trip, weights_only loading, clear refusals, run-folder lookup."""

import json
import pickle

import pytest
import torch

from pointuv.methods.base import apply_overrides
from pointuv.train.checkpoint import (
    CheckpointError,
    config_differences,
    find_checkpoint,
    load_checkpoint,
    load_models,
    load_stage_model,
    load_weights,
    save_checkpoint,
)
from pointuv.train.loop import train_stage
from tests.method_checks import TinyMethod, check_checkpoint_roundtrip, tiny_method, write_synthetic_dataset


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("synth"), num_shapes=3, num_test=1)


@pytest.fixture(scope="module")
def trained(synth, tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    return run, train_stage(tiny_method(), "main", synth, run, steps=3, progress=False)


def _other_hidden(hidden: int) -> TinyMethod:
    m = tiny_method()
    return TinyMethod(apply_overrides(m.cfg, {"methods": {"tiny": {"hidden": hidden}}}))


def test_roundtrip_is_exact(synth, tmp_path):
    model = check_checkpoint_roundtrip(tiny_method(), "main", synth, tmp_path)
    assert not model.training


def test_checkpoint_contents_are_plain(trained):
    _, path = trained
    state = torch.load(path, map_location="cpu", weights_only=True)
    assert state["format"] == "pointuv-checkpoint/1"
    assert {"model", "ema", "optimizer", "lr_scheduler", "rng", "config", "stage_config", "step", "stage_key"} <= set(
        state
    )
    assert json.loads(state["config"])["train"]["batch_size"] == 4
    assert state["method_class"] == "TinyMethod" and state["stage"] == "main"
    assert not list(path.parent.glob(".*tmp*")), "temporary files left behind"


def test_options_change_the_stage_key_and_are_named_in_the_refusal(trained):
    _, path = trained
    with pytest.raises(CheckpointError, match=r"trained with another config .* options\.hidden: 32 -> 16"):
        load_stage_model(_other_hidden(16), "main", path)


def test_architecture_mismatch_names_keys_and_shapes(trained):
    _, path = trained
    with pytest.raises(
        CheckpointError,
        match=r"architecture does not match the config; shape mismatches: .*"
        r"net\.0\.weight: checkpoint \(32, 10\) vs config \(16, 10\)",
    ):
        load_stage_model(_other_hidden(16), "main", path, strict_config=False)


def test_missing_and_unexpected_keys_are_listed():
    net = torch.nn.Sequential(torch.nn.Linear(2, 2))
    weights = {"0.weight": torch.zeros(2, 2), "1.bias": torch.zeros(2)}
    with pytest.raises(CheckpointError, match=r"ckpt\.pt: .*missing keys: 0\.bias; unexpected keys: 1\.bias"):
        load_weights(net, weights, "ckpt.pt")


class _OtherMethod(TinyMethod):
    name = "other"


def test_checkpoint_of_another_method_or_stage_is_refused(trained, tmp_path):
    _, path = trained
    with pytest.raises(
        CheckpointError,
        match=(
            r"holds stage 'main' of method 'tiny' \(class TinyMethod\), "
            r"expected stage 'main' of method 'other' \(class _OtherMethod\)"
        ),
    ):
        load_stage_model(_OtherMethod(tiny_method().cfg), "main", path)
    state = load_checkpoint(path)
    state["stage"] = "coarse"
    fake = save_checkpoint(tmp_path / "coarse.pt", state)
    with pytest.raises(CheckpointError, match=r"holds stage 'coarse' of method 'tiny'.*expected stage 'main'"):
        load_stage_model(tiny_method(), "main", fake)


def test_unsafe_or_foreign_files_are_refused(tmp_path):
    evil = tmp_path / "evil.pt"
    evil.write_bytes(pickle.dumps(_OtherMethod, protocol=2))  # arbitrary globals: weights_only must refuse them
    with pytest.raises(CheckpointError, match=r"evil\.pt: not a loadable checkpoint .*weights_only"):
        load_checkpoint(evil)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(CheckpointError, match=r"foreign\.pt: not a pointuv checkpoint \(format None"):
        load_checkpoint(foreign)
    with pytest.raises(FileNotFoundError, match=r"nothing\.pt: checkpoint not found"):
        load_checkpoint(tmp_path / "nothing.pt")


def test_run_folder_lookup(trained):
    run, path = trained
    m = tiny_method()
    assert find_checkpoint(run, m, "main") == path
    models = load_models(m, run)
    assert set(models) == {"main"}
    assert set(load_models(m, path)) == {"main"} and set(load_models(m, {"main": path.parent})) == {"main"}
    with pytest.raises(
        FileNotFoundError,
        match=(
            r"no checkpoint for stage 'main' of method 'tiny' at this config "
            r".*trained stages here: main-[0-9a-f]+ \(TinyMethod main\)"
        ),
    ):
        find_checkpoint(run, _other_hidden(8), "main")
    with pytest.raises(CheckpointError, match=r"no stage\(s\) fine"):
        load_models(m, {"main": path, "fine": path})


def test_config_differences_lists_changed_and_absent_keys():
    diff = config_differences({"a": {"b": 1, "c": 2}}, {"a": {"b": 3}, "d": 4})
    assert diff == ["a.b: 1 -> 3", "a.c: 2 -> '<absent>'", "d: '<absent>' -> 4"]
