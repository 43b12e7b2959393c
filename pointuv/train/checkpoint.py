"""Stage checkpoints: format, atomic saving, safe loading, compatibility checks, lookup.

A run folder holds one sub-folder per trained stage, named by the stage's content key
(`Method.stage_key(stage)`, e.g. ``coarse-3f2a...``), so method variants whose stage configs
agree share it::

    RUN_DIR/<stage_key>/checkpoint.pt     latest state (atomic; overwritten every checkpoint_every)
    RUN_DIR/<stage_key>/stage_config.json what the key hashes
    RUN_DIR/<stage_key>/config.yaml       resolved config of the run that trained it
    RUN_DIR/<stage_key>/log.jsonl         training log

`checkpoint.pt` is a `torch.save` of a plain dict that loads with ``weights_only=True``:

    format          "pointuv-checkpoint/1"
    method_class    the Method subclass name ("PointUV")
    variant         registry name of the variant that trained it ("pointuv")
    stage           "coarse" | "fine" | ...
    stage_key       content key of stage_config
    stage_config    JSON string (`Method.stage_config(stage)`)
    config          JSON string of the whole resolved config
    step            optimiser steps taken
    model, ema      state dicts of the network and of its EMA (sampling uses "ema")
    optimizer       AdamW state dict
    lr_scheduler    CyclicCosineLR state dict
    rng             {"seed": train.seed, "scheme": ...}: all randomness is a pure function of
                    (seed, step, sample index), so the step counter is the generator state
    dataset         {"root", "split", "num_shapes", "ids_sha1"} of the training data
    world_size, num_parameters, torch_version
    imported        only in checkpoints converted from another release (`pointuv import-checkpoint`):
                    {"format", "source", "source_sha1", "source_key", "network", "stripped_prefix"};
                    then step is 0, optimizer / lr_scheduler are empty and model == ema
"""

from __future__ import annotations

import json
import pickle
import re
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import nn

from pointuv.config import to_dict
from pointuv.errors import MissingInputError, PointUVError, path_problem
from pointuv.io import atomic_path, read_json

FORMAT = "pointuv-checkpoint/1"


def stage_record(method, stage: str) -> dict[str, Any]:
    """The fields that say what a checkpoint of `method`'s `stage` is, the same for a trained and
    an imported one: the format, the method's class and variant, the stage's key and recipe
    (`stage_config`, JSON) and the whole config (JSON)."""
    return {
        "format": FORMAT,
        "method_class": type(method).__name__,
        "variant": method.variant,
        "stage": stage,
        "stage_key": method.stage_key(stage),
        "stage_config": json.dumps(method.stage_config(stage), sort_keys=True),
        "config": json.dumps(to_dict(method.cfg), sort_keys=True),
    }


CHECKPOINT_FILE = "checkpoint.pt"
STAGE_CONFIG_FILE = "stage_config.json"
RNG_SCHEME = "derive_seed(train.seed, step, index): per-sample generators, batch order and dropout"


class CheckpointError(PointUVError, ValueError):
    """A checkpoint that is missing, unreadable, or does not fit the method, stage or config."""


# --------------------------------------------------------------------------- files


def save_checkpoint(path: str | Path, state: Mapping[str, Any]) -> Path:
    """Write `state` (plain containers and tensors only) atomically."""
    path = Path(path)
    with atomic_path(path) as tmp:
        # through a Python file object: a full disk then raises OSError(ENOSPC) naming the file,
        # where torch's own writer reports an opaque "unexpected pos"
        with open(tmp, "wb") as f:
            torch.save(dict(state), f)
    return path


def read_torch_file(path: str | Path) -> Any:
    """`torch.load(path, weights_only=True)` on the CPU, for any checkpoint (ours or imported).

    Raises:
        FileNotFoundError: no file at `path`.
        CheckpointError: truncated, not a torch file, or holding objects other than plain
            containers and tensors (refused by weights_only), with torch's reason.
    """
    path = Path(path)
    problem = path_problem(path)
    if problem == "file not found":
        raise MissingInputError(f"{path}: checkpoint not found")
    if problem is not None:
        raise CheckpointError(f"{path}: checkpoint {problem}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except MemoryError:
        raise
    except Exception as e:  # noqa: BLE001 - damaged bytes make torch raise anything (UnicodeDecodeError, KeyError, ...)
        raise CheckpointError(f"{path}: not a loadable checkpoint ({_load_reason(e)})") from None


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint on the CPU with ``weights_only=True``.

    Raises:
        FileNotFoundError: no file at `path`.
        CheckpointError: not loadable safely (a file that contains code is refused, never
            loaded), truncated, a symlink loop, or not a pointuv checkpoint.
    """
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_FILE
    state = read_torch_file(path)
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"{path}: not a pointuv checkpoint (format {found!r}, expected {FORMAT!r})")
    return state


def _load_reason(e: BaseException) -> str:
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    if isinstance(e, pickle.UnpicklingError) and any(
        "weights only" in ln.lower() or "weightsunpickler" in ln.lower() for ln in lines
    ):
        # torch's weights_only refusal. Keep the line that says what the file tried to run;
        # drop torch's advice to retry with weights_only=False, which would run it.
        why = [ln for ln in lines if "GLOBAL" in ln]
        detail = "it references objects beyond plain tensors and containers"
        if why:
            detail = why[0].split("WeightsUnpickler error: ")[-1]
            detail = re.split(r" was not an allowed global| whose module .* is blocked|\. Please use", detail)[0]
            detail = detail.replace("Unsupported global: ", "unsupported ").replace("Trying to load ", "")
        return f"the file contains code and is refused by weights_only=True, never run: {detail}"
    return lines[0] if lines else type(e).__name__


def stage_weights(state: Mapping[str, Any], key: str, where: str | Path) -> Mapping[str, torch.Tensor]:
    """`state[key]` ("model" or "ema"), checked: a CheckpointError if it is missing or any
    floating-point tensor in it is NaN or infinite."""
    weights = state.get(key)
    if not isinstance(weights, Mapping):
        have = ", ".join(sorted(map(str, state))) or "nothing"
        what = "the EMA weights sampling uses" if key == "ema" else "the network weights"
        raise CheckpointError(f"{where}: checkpoint has no {key!r} entry ({what}); it holds: {have}")
    bad = [
        k
        for k, v in weights.items()
        if torch.is_tensor(v) and v.is_floating_point() and not bool(torch.isfinite(v).all())
    ]
    if bad:
        shown = ", ".join(bad[:4]) + (f", ... ({len(bad)} in all)" if len(bad) > 4 else "")
        raise CheckpointError(
            f"{where}: {key!r} weights hold NaN or infinite values ({shown}); the training "
            "diverged or the file is damaged, so it would sample garbage"
        )
    return weights


# --------------------------------------------------------------------------- compatibility


def _flatten(node: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(node, dict):
        out: dict[str, Any] = {}
        for k, v in node.items():
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: node}


def config_differences(saved: Mapping[str, Any], current: Mapping[str, Any], limit: int = 8) -> list[str]:
    """Human-readable differences between two nested configs: ["fine.p_hybrid: 0.3 -> 1.0", ...]."""
    a, b = _flatten(dict(saved)), _flatten(dict(current))
    missing = object()
    lines = [
        f"{k}: {a.get(k, '<absent>')!r} -> {b.get(k, '<absent>')!r}"
        for k in sorted(set(a) | set(b))
        if a.get(k, missing) != b.get(k, missing)
    ]
    return lines[:limit] + ([f"... and {len(lines) - limit} more"] if len(lines) > limit else [])


def check_stage(state: Mapping[str, Any], method, stage: str, where: str | Path, strict_config: bool = True) -> None:
    """Refuse a checkpoint of another method class or stage, or (strict) of another stage config.

    Raises:
        CheckpointError: naming the file, what it holds and what was expected.
    """
    cls = type(method).__name__
    if state.get("stage") != stage or state.get("method_class") != cls:
        raise CheckpointError(
            f"{where}: holds stage {state.get('stage')!r} of method {state.get('variant')!r} "
            f"(class {state.get('method_class')}), expected stage {stage!r} of method {method.variant!r} (class {cls})"
        )
    key = method.stage_key(stage)
    if strict_config and state.get("stage_key") != key:
        saved = json.loads(state.get("stage_config") or "{}")
        diff = config_differences(saved, method.stage_config(stage))
        raise CheckpointError(
            f"{where}: stage {stage!r} was trained with another config (key {state.get('stage_key')}, "
            f"expected {key}); differences (checkpoint -> current): {'; '.join(diff) or 'none listed'}"
        )


def load_weights(model: nn.Module, weights: Mapping[str, torch.Tensor], where: str | Path) -> None:
    """`model.load_state_dict(weights)` with an error that names every mismatched key and shape.

    Raises:
        CheckpointError: the checkpoint's architecture differs from `model`'s (the config that
            built it), listing missing keys, unexpected keys and shape mismatches.
    """
    expected = model.state_dict()
    missing = sorted(set(expected) - set(weights))
    unexpected = sorted(set(weights) - set(expected))
    shapes = [
        f"{k}: checkpoint {tuple(weights[k].shape)} vs config {tuple(expected[k].shape)}"
        for k in sorted(set(expected) & set(weights))
        if tuple(weights[k].shape) != tuple(expected[k].shape)
    ]
    if missing or unexpected or shapes:
        parts = []
        for label, items in (("missing keys", missing), ("unexpected keys", unexpected), ("shape mismatches", shapes)):
            if items:
                shown = ", ".join(items[:6]) + (f", ... ({len(items)} in all)" if len(items) > 6 else "")
                parts.append(f"{label}: {shown}")
        raise CheckpointError(f"{where}: network architecture does not match the config; " + "; ".join(parts))
    model.load_state_dict(dict(weights))


# --------------------------------------------------------------------------- lookup and loading


def stage_dir(run_dir: str | Path, method, stage: str) -> Path:
    """Folder of `stage`'s checkpoint inside a run folder."""
    return Path(run_dir) / method.stage_key(stage)


def _stage_dirs(run_dir: Path) -> list[str]:
    out = []
    for d in sorted(p for p in run_dir.iterdir() if (p / CHECKPOINT_FILE).is_file()):
        info = read_json((d / STAGE_CONFIG_FILE)) if (d / STAGE_CONFIG_FILE).is_file() else {}
        out.append(f"{d.name} ({info.get('method_class', '?')} {info.get('stage', '?')})")
    return out


def find_checkpoint(run_dir: str | Path, method, stage: str) -> Path:
    """`RUN_DIR/<stage_key>/checkpoint.pt` for `method`'s `stage`.

    Raises:
        FileNotFoundError: listing the trained stages the run folder does have.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise MissingInputError(f"{run_dir}: run folder not found")
    path = stage_dir(run_dir, method, stage) / CHECKPOINT_FILE
    if not path.is_file():
        have = _stage_dirs(run_dir)
        raise MissingInputError(
            f"{run_dir}: no checkpoint for stage {stage!r} of method {method.variant!r} at this config "
            f"(expected folder {path.parent.name}); trained stages here: {', '.join(have) or 'none'}"
        )
    return path


def load_stage_model(
    method,
    stage: str,
    path: str | Path,
    *,
    ema: bool = True,
    device: str | torch.device = "cpu",
    strict_config: bool = True,
) -> nn.Module:
    """A network for `stage` with the checkpoint's (EMA) weights, in eval mode on `device`.

    Args:
        path: a checkpoint file or its stage folder.
        ema: load the EMA weights (what sampling uses) rather than the raw ones.
        strict_config: also require the checkpoint's stage key to equal the current one.
    """
    state = load_checkpoint(path)
    check_stage(state, method, stage, path, strict_config=strict_config)
    model = method.build_model(stage)
    load_weights(model, stage_weights(state, "ema" if ema else "model", path), path)
    return model.to(device).eval()


def load_models(
    method,
    checkpoints: str | Path | Mapping[str, str | Path],
    *,
    ema: bool = True,
    device: str | torch.device = "cpu",
    strict_config: bool = True,
) -> dict[str, nn.Module]:
    """Every stage's network, ready for `method.sample`.

    Args:
        checkpoints: a run folder (each stage found by its stage key), a single checkpoint
            file or stage folder (single-stage methods), or {stage: file or folder}.
    """
    stages = method.stages()
    if isinstance(checkpoints, Mapping):
        paths = {s: Path(p) for s, p in checkpoints.items()}
        extra = sorted(set(paths) - set(stages))
        if extra:
            raise CheckpointError(
                f"method {method.variant!r} has no stage(s) {', '.join(extra)} (stages: {', '.join(stages)})"
            )
        for s in stages:
            if s not in paths:
                raise CheckpointError(f"no checkpoint given for stage {s!r} of method {method.variant!r}")
    else:
        root = Path(checkpoints)
        if root.is_file() or (root / CHECKPOINT_FILE).is_file():
            if len(stages) != 1:
                raise CheckpointError(
                    f"{root}: one checkpoint given but method {method.variant!r} has stages {', '.join(stages)}; "
                    "pass the run folder or STAGE=PATH for each stage"
                )
            paths = {stages[0]: root}
        else:
            paths = {s: find_checkpoint(root, method, s) for s in stages}
    return {
        s: load_stage_model(method, s, paths[s], ema=ema, device=device, strict_config=strict_config) for s in stages
    }
