"""Converting checkpoint files between the authors' release and pointuv's checkpoint format.

`import_authors_checkpoint` reads one of their `ckpt.pth` files (``{"model_ema": state_dict}``,
``weights_only=True``, a `module.` prefix tolerated), maps it with `pointuv.interop.authors`
onto the network a config builds for a method's stage, and writes a normal pointuv checkpoint
(`pointuv.train.checkpoint`): `pointuv sample`, `bench`, `evaluate` and `regress` take it like a
trained one. `export_authors_checkpoint` writes a pointuv checkpoint's weights back in their
layout; import then export gives back the same keys, dtypes and bytes.

Only configs whose networks compute the authors' function are accepted (the wiring in
`AUTHORS_WIRING`, on top of the shape check of every tensor); docs/authors.md has the commands.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from pointuv.config import Config, config_from_mapping, save_config
from pointuv.errors import SettingError
from pointuv.interop.authors import authors_to_pointuv, detect_network, network_of, pointuv_to_authors, strip_prefix
from pointuv.io import atomic_path, atomic_write_json, sha1_file
from pointuv.methods.base import Method
from pointuv.train.checkpoint import (
    CHECKPOINT_FILE,
    RNG_SCHEME,
    STAGE_CONFIG_FILE,
    CheckpointError,
    load_checkpoint,
    read_torch_file,
    save_checkpoint,
    stage_record,
)

AUTHORS_FORMAT = "authors"
EMA_KEY, RAW_KEY = "model_ema", "model"  # their file: the EMA weights ("model" only when EMA is off)

# Config fields that change the function without changing any tensor shape: the values the
# authors' networks need (docs/authors.md, "Wiring").
AUTHORS_WIRING: dict[str, tuple[tuple[str, Any], ...]] = {
    "coarse": (
        ("coarse.level0_skip", "xyz"),
        ("coarse.shape_encoder_activation", "relu"),
        ("coarse.style_projection", False),
        ("coarse.voxel_resolution_multiplier", 1.0),
        ("coarse.center_multiplier", 1.0),
    ),
    "fine": (("fine.norm_groups", 16), ("fine.num_heads", 1)),
}


class AuthorsCheckpointError(CheckpointError):
    """An authors' checkpoint that cannot be converted (the message names the file and why)."""


def check_wiring(cfg: Config, stage: str, where: str | Path) -> None:
    """Refuse a config whose `stage` network would not compute the authors' function.

    Raises:
        AuthorsCheckpointError: listing each field, its value and the value needed.
    """
    wrong = []
    for path, need in AUTHORS_WIRING.get(stage, ()):
        node: Any = cfg
        for part in path.split("."):
            node = getattr(node, part)
        if node != need:
            wrong.append(f"{path} is {node!r}, theirs {need!r}")
    if wrong:
        raise AuthorsCheckpointError(
            f"{where}: the config's {stage} network is not wired as the authors' "
            f"(use configs/paper/*.yaml): {'; '.join(wrong)}"
        )


def read_authors_state(src: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The state dict inside one of their `ckpt.pth` files, and where it came from.

    Returns:
        (state dict without a `module.` prefix, {"source_key", "stripped_prefix"}).
    Raises:
        FileNotFoundError: no file.
        CheckpointError: truncated or not a torch file, objects other than plain tensors,
            no "model_ema" / "model" entry, or entries that are not tensors (listed).
    """
    data = read_torch_file(src)
    if not isinstance(data, dict) or not ({EMA_KEY, RAW_KEY} & set(data)):
        found = sorted(map(str, data)) if isinstance(data, dict) else type(data).__name__
        raise AuthorsCheckpointError(
            f"{src}: not an authors' checkpoint (expected a dict with {EMA_KEY!r}, found {found})"
        )
    key = EMA_KEY if EMA_KEY in data else RAW_KEY
    state = data[key]
    if not isinstance(state, dict):
        raise AuthorsCheckpointError(f"{src}: {key!r} is a {type(state).__name__}, not a state dict")
    bad = sorted(
        f"{k} ({type(v).__name__})"
        for k, v in state.items()
        if not (isinstance(k, str) and isinstance(v, torch.Tensor))
    )
    if bad:
        raise AuthorsCheckpointError(
            f"{src}: {key!r} holds entries that are not plain tensors: {', '.join(bad[:8])}"
            + (f", ... ({len(bad)} in all)" if len(bad) > 8 else "")
        )
    state, stripped = strip_prefix(state)
    return state, {"source_key": key, "stripped_prefix": stripped}


def _output_paths(out: Path, stage_key: str) -> tuple[Path, Path | None]:
    """(checkpoint file, stage folder or None): OUT.pt / OUT.pth is the file itself, anything
    else is a run folder that gets OUT/<stage_key>/checkpoint.pt, as `pointuv train` writes."""
    if out.suffix in (".pt", ".pth"):
        return out, None
    return out / stage_key / CHECKPOINT_FILE, out / stage_key


def _refuse_existing(path: Path, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise AuthorsCheckpointError(f"{path}: exists; pass --overwrite to replace it")


def import_authors_checkpoint(
    src: str | Path, *, stage: str, method: Method, out: str | Path, overwrite: bool = False
) -> Path:
    """Convert one of their checkpoints into a pointuv checkpoint of `method`'s `stage` at its config.

    Args:
        src: their `ckpt.pth`.
        stage: "coarse" or "fine"; must be the network the file holds.
        method: the method (its registry name and the config the checkpoint will be used with,
            e.g. configs/paper/chair.yaml; a CLIP-conditioned file needs a conditional config such
            as configs/paper/chair-text.yaml) whose stage key the checkpoint gets.
        out: a checkpoint file (*.pt / *.pth) or a run folder (OUT/<stage_key>/checkpoint.pt).
    Returns:
        The checkpoint file written.
    Raises:
        AuthorsCheckpointError / CheckpointError: wrong stage, wiring, unreadable file, or every
            unmapped, missing and mis-shaped key (listed).
    """
    src, out = Path(src), Path(out)
    state, origin = read_authors_state(src)
    network = _held_network(src, state, stage, method)
    weights = _mapped_weights(src, state, network, stage, method)
    key = method.stage_key(stage)
    path, folder = _output_paths(out, key)
    _refuse_existing(path, overwrite)
    imported = {
        "format": AUTHORS_FORMAT,
        "source": str(src),
        "source_sha1": sha1_file(src),
        "network": network,
        **origin,
    }
    save_checkpoint(path, _imported_checkpoint(method, stage, weights, imported))
    if folder is not None:  # what `pointuv train` writes beside a checkpoint, so the folder reads the same
        atomic_write_json(
            folder / STAGE_CONFIG_FILE,
            {
                "method_class": type(method).__name__,
                "variant": method.variant,
                "stage": stage,
                "stage_key": key,
                "stage_config": method.stage_config(stage),
            },
        )
        save_config(method.cfg, folder / "config.yaml")
    return path


def _held_network(src: Path, state: dict, stage: str, m: Method) -> str:
    """The authors' network `state` holds ("coarse", "fine", "fine_clip", ...), checked to be
    `stage`'s, wired as `m`'s config says, and conditional exactly when the config is."""
    try:
        network = detect_network(state)
    except ValueError as e:
        raise AuthorsCheckpointError(f"{src}: {e}") from None
    held = network.split("_")[0]
    if held != stage:
        raise AuthorsCheckpointError(
            f"{src}: holds the authors' {held} network ({network}), but stage {stage!r} was asked for"
        )
    if stage not in m.stages():
        raise AuthorsCheckpointError(f"method {m.variant!r} has no stage {stage!r} (stages: {', '.join(m.stages())})")
    check_wiring(m.cfg, stage, src)
    conditional = network.endswith("_clip")
    if conditional != (getattr(m.cfg, stage).cond_dim > 0):
        hint = (
            "a CLIP-conditioned network: use a conditional config (e.g. configs/paper/chair-text.yaml)"
            if conditional
            else f"an unconditional network, but {stage}.cond_dim is {getattr(m.cfg, stage).cond_dim}"
        )
        raise AuthorsCheckpointError(f"{src}: holds {hint}")
    return network


def _mapped_weights(src: Path, state: dict, network: str, stage: str, m: Method) -> dict[str, torch.Tensor]:
    """`state`'s weights under pointuv's names, shapes and dtypes for `m`'s `stage` network
    (built on the meta device: no memory); every unmapped, missing or mis-shaped key is refused."""
    with torch.device("meta"):
        expected = m.build_model(stage).state_dict()
    try:
        weights = authors_to_pointuv(state, network, expected, str(src))
    except ValueError as e:
        raise AuthorsCheckpointError(str(e)) from None
    dtypes = [f"{k}: {w.dtype} vs {expected[k].dtype}" for k, w in weights.items() if w.dtype != expected[k].dtype]
    if dtypes:
        raise AuthorsCheckpointError(f"{src}: dtype mismatches: {', '.join(dtypes[:8])}")
    return weights


def _imported_checkpoint(m: Method, stage: str, weights: dict[str, torch.Tensor], imported: dict) -> dict:
    """A pointuv checkpoint of `m`'s `stage` at step 0 holding `weights` as model and EMA, with
    the `imported` record (the source file, its hash, the network) in place of a training run's."""
    return {
        **stage_record(m, stage),
        "step": 0,
        "model": weights,
        "ema": weights,
        "optimizer": {},
        "lr_scheduler": {},
        "rng": {"seed": m.cfg.train.seed, "scheme": RNG_SCHEME},
        "dataset": {"root": "authors' release", "split": "train", "num_shapes": None, "ids_sha1": None},
        "world_size": None,
        "num_parameters": sum(w.numel() for w in weights.values()),
        "torch_version": str(torch.__version__),
        "imported": imported,
    }


def export_authors_checkpoint(
    src: str | Path, out: str | Path, *, weights: str = "ema", overwrite: bool = False
) -> Path:
    """Write a pointuv checkpoint's coarse or fine weights as one of their `ckpt.pth` files.

    Args:
        src: a pointuv checkpoint file or stage folder (paper-sized, the authors' wiring).
        out: the file to write, ``{"model_ema": state_dict}`` in their key order.
        weights: "ema" (what sampling uses) or "model" (the raw weights).
    Raises:
        CheckpointError: not a pointuv checkpoint of a coarse or fine stage, other wiring, or
            keys / shapes their network does not have (listed).
    """
    src, out = Path(src), Path(out)
    state = load_checkpoint(src)
    stage = state.get("stage")
    if stage not in ("coarse", "fine"):
        raise AuthorsCheckpointError(f"{src}: holds stage {stage!r}; the authors' networks are a coarse and a fine one")
    if weights not in ("ema", "model"):
        raise SettingError(f"weights={weights!r}: expected 'ema' or 'model'")
    # a checkpoint written before a key moved (bench.gate_level -> gate.level ...) reads as its new one
    cfg = config_from_mapping(json.loads(state["config"]), where=f"{src} (saved config)")
    check_wiring(cfg, stage, src)
    network = network_of(stage, getattr(cfg, stage).cond_dim > 0)
    try:
        theirs = pointuv_to_authors(state[weights], network, str(src))
    except ValueError as e:
        raise AuthorsCheckpointError(str(e)) from None
    _refuse_existing(out, overwrite)
    with atomic_path(out) as tmp:
        torch.save({EMA_KEY: theirs}, tmp)
    return out
