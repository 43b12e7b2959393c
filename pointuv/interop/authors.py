"""The key mapping between the authors' released state dicts and pointuv's networks.

The authors of Point-UV diffusion release four networks (their `ckpt.pth` files hold
``{"model_ema": state_dict}``); `authors_keys.json` beside this module lists every key, shape
and dtype of each. With the paper configs (`configs/paper/*.yaml`) our networks compute the
same functions, so a state dict maps tensor for tensor, by the rules below (docs/authors.md).

Coarse network (theirs top level -> ours; `p` is a position inside an SA / FP group):

    ===========================================  ===========================================  ==========
    authors' key                                 pointuv key                                  tensor
    ===========================================  ===========================================  ==========
    sa_layers.i.p.{voxel_layers,point_features}  backbone.sa_convs.i.p.*                      copy
    sa_layers.i[.p].mlps.0.layers.j              backbone.sa_modules.i.mlp.j                  copy
    global_att.*                                 backbone.global_attention.*                  copy
    fp_layers.j.0.mlp.layers.k                   backbone.fp_mlps.j.k                         copy
    fp_layers.j.p.* (p >= 1)                     backbone.fp_convs.j.(p-1).*                  copy
    *.point_features.layers.k / classifier.0.layers.k   *.point_features.k / classifier.0.k  copy
    classifier.2, embedf.*                       backbone.classifier.2, backbone.embedf.*     copy
    shape_encoder.fc1 / fc2 / fc3                shape_encoder.texel_mlp.0 / 2 / 4            Conv1d->Conv2d
    shape_encoder.fc_final                       shape_encoder.proj                           Conv1d->Linear
    label_emb.weight                             style_embed.0.weight                         copy
    fc1 / fc2 (CLIP input)                       cond_mlp.0 / cond_mlp.2                      copy
    ===========================================  ===========================================  ==========

Fine network (guided-diffusion U-Net plus its per-texel shape encoder):

    ===========================================  ===========================================  ==========
    input_blocks.0.0                             unet.input_conv                              copy
    input_blocks.i.0.op                          unet.encoder.(i-1).resample.op               copy
    input_blocks.i.0 (ResBlock) / .1 (attention) unet.encoder.(i-1).res / .attn               copy
    middle_block.0 / .1 / .2                     unet.middle.0.res / .0.attn / .1.res         copy
    output_blocks.i.0 / .1 (attention)           unet.decoder.i.res / .attn                   copy
    output_blocks.i.{1,2}.conv (upsampling)      unet.decoder.i.resample.conv                 copy
    time_embed.*, text_embedding.* (CLIP), out.* unet.time_embed.*, unet.cond_embed.*, unet.out.*  copy
    ResBlock: out_layers.0 / out_layers.3 / skip_connection   out_norm / out_layers.2 / skip  copy
    shape_encoder.fc1 / fc2 / fc3 / fc_final     shape_encoder.local.0 / local.2 / glob / head  Conv1d->Conv2d
    ===========================================  ===========================================  ==========

Input-column permutations (dim 1 of the first layer that sees the input): their per-point input
is [z_t, xyz, normal, f_g], ours [xyz, normal, z_t, f_g] (`sa_layers.0.0.voxel_layers.0` and
`sa_layers.0.0.point_features.layers.0`); their shape map is [position, normal, mask], ours
[normal, mask, coord] (`shape_encoder.fc1` of both networks). Every transform is a reshape or a
column gather, so authors -> pointuv -> authors gives back the same bytes.
"""

from __future__ import annotations

import functools
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import torch

from pointuv.errors import PointUVError, SettingError

KEYS_FILE = Path(__file__).with_name("authors_keys.json")
NETWORKS = ("coarse_unconditional", "coarse_clip", "fine_unconditional", "fine_clip")
PREFIX = "module."  # DataParallel / DDP wrappers (their EMA copies have none; tolerated)


class AuthorsMappingError(PointUVError, ValueError):
    """A state dict that does not map onto the other side's network; the message lists the keys."""


@dataclass(frozen=True)
class KeyMap:
    """How one authors' tensor becomes one pointuv tensor.

    Attributes:
        ours: the pointuv state-dict key.
        reshape: "copy" | "conv1d_to_conv2d" ((O, I, 1) -> (O, I, 1, 1)) | "conv1d_to_linear" ((O, I, 1) -> (O, I)).
        permute: None | "point_input" | "shape_map": the input-column order to convert (dim 1).
    """

    ours: str
    reshape: str = "copy"
    permute: str | None = None


# --------------------------------------------------------------------------- the layouts


@functools.lru_cache(maxsize=1)
def _layouts() -> dict[str, dict]:
    data = json.loads(KEYS_FILE.read_text())
    return {k: v for k, v in data.items() if k in NETWORKS}


def authors_layout(network: str) -> list[tuple[str, tuple[int, ...], str]]:
    """Every (key, shape, dtype) of one of the authors' four networks, in their state-dict order."""
    if network not in NETWORKS:
        raise AuthorsMappingError(f"unknown authors' network {network!r}; known: {', '.join(NETWORKS)}")
    return [(k, tuple(s), dt) for k, s, dt in _layouts()[network]["keys"]]


def authors_parameter_count(network: str) -> int:
    """The parameter count of one of the authors' networks (e.g. 27,799,302 for the coarse one)."""
    return int(_layouts()[network]["parameters"])


def network_of(stage: str, conditional: bool) -> str:
    """The authors' network name of a pointuv stage: ("coarse", False) -> "coarse_unconditional"."""
    if stage not in ("coarse", "fine"):
        raise SettingError(f"the authors release a coarse and a fine network, not {stage!r}")
    return f"{stage}_{'clip' if conditional else 'unconditional'}"


def detect_network(keys) -> str:
    """Which of the four networks a state dict's keys are (by their distinctive keys).

    Raises:
        AuthorsMappingError: keys of neither a coarse nor a fine network.
    """
    keys = set(keys)
    coarse = any(k.startswith("sa_layers.") for k in keys)
    fine = any(k.startswith("input_blocks.") for k in keys)
    if coarse == fine:
        sample = ", ".join(sorted(keys)[:4]) or "none"
        raise AuthorsMappingError(
            f"keys are of neither the authors' coarse nor their fine network (first keys: {sample})"
        )
    if coarse:
        return network_of("coarse", "fc1.weight" in keys)
    return network_of("fine", any(k.startswith("text_embedding.") for k in keys))


def strip_prefix(state: Mapping[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], bool]:
    """Drop a `module.` prefix carried by every key; returns (state, whether it was stripped)."""
    if state and all(k.startswith(PREFIX) for k in state):
        return {k[len(PREFIX) :]: v for k, v in state.items()}, True
    return dict(state), False


# --------------------------------------------------------------------------- key rules

Rule = tuple[re.Pattern, Callable[[re.Match], KeyMap]]


def _r(pattern: str, fn: Callable[[re.Match], KeyMap]) -> Rule:
    return re.compile(pattern), fn


def _inner_pvconv(rest: str) -> str:
    """Inside a PVConv: their SharedMLP wraps its layers in `.layers`, ours is the Sequential."""
    return re.sub(r"^point_features\.layers\.", "point_features.", rest)


_RESBLOCK = (("out_layers.0.", "out_norm."), ("out_layers.3.", "out_layers.2."), ("skip_connection.", "skip."))


def _inner_resblock(rest: str) -> str:
    for theirs, ours in _RESBLOCK:
        if rest.startswith(theirs):
            return ours + rest[len(theirs) :]
    return rest


def _unet_block(prefix: str, rest: str) -> str:
    """One entry of their TimestepEmbedSequential -> our Stage (res / attn / resample)."""
    head = rest.split(".")[0]
    if head in ("op", "conv"):  # Downsample(op) / Upsample(conv)
        return f"{prefix}.resample.{rest}"
    if head in ("norm", "qkv", "proj_out"):  # AttentionBlock
        return f"{prefix}.attn.{rest}"
    return f"{prefix}.res.{_inner_resblock(rest)}"


COARSE_RULES: list[Rule] = [
    _r(
        r"^sa_layers\.(\d+)\.(\d+)\.((?:voxel_layers|point_features)\..+)$",
        lambda m: KeyMap(
            f"backbone.sa_convs.{m[1]}.{m[2]}.{_inner_pvconv(m[3])}",
            permute="point_input"
            if (m[1], m[2], m[3]) in (("0", "0", "voxel_layers.0.weight"), ("0", "0", "point_features.layers.0.weight"))
            else None,
        ),
    ),
    _r(
        r"^sa_layers\.(\d+)(?:\.\d+)?\.mlps\.0\.layers\.(.+)$",
        lambda m: KeyMap(f"backbone.sa_modules.{m[1]}.mlp.{m[2]}"),
    ),
    _r(r"^global_att\.(.+)$", lambda m: KeyMap(f"backbone.global_attention.{m[1]}")),
    _r(r"^fp_layers\.(\d+)\.0\.mlp\.layers\.(.+)$", lambda m: KeyMap(f"backbone.fp_mlps.{m[1]}.{m[2]}")),
    _r(
        r"^fp_layers\.(\d+)\.([1-9]\d*)\.(.+)$",
        lambda m: KeyMap(f"backbone.fp_convs.{m[1]}.{int(m[2]) - 1}.{_inner_pvconv(m[3])}"),
    ),
    _r(r"^classifier\.0\.layers\.(.+)$", lambda m: KeyMap(f"backbone.classifier.0.{m[1]}")),
    _r(r"^(classifier\.2|embedf\.[02])\.(weight|bias)$", lambda m: KeyMap(f"backbone.{m[1]}.{m[2]}")),
    _r(
        r"^shape_encoder\.fc([123])\.(weight|bias)$",
        lambda m: KeyMap(
            f"shape_encoder.texel_mlp.{2 * (int(m[1]) - 1)}.{m[2]}",
            reshape="conv1d_to_conv2d",
            permute="shape_map" if m[1] == "1" and m[2] == "weight" else None,
        ),
    ),
    _r(
        r"^shape_encoder\.fc_final\.(weight|bias)$",
        lambda m: KeyMap(f"shape_encoder.proj.{m[1]}", reshape="conv1d_to_linear"),
    ),
    _r(r"^label_emb\.weight$", lambda m: KeyMap("style_embed.0.weight")),
    _r(r"^fc([12])\.(weight|bias)$", lambda m: KeyMap(f"cond_mlp.{2 * (int(m[1]) - 1)}.{m[2]}")),
]

_FINE_ENCODER = {"fc1": "local.0", "fc2": "local.2", "fc3": "glob", "fc_final": "head"}

FINE_RULES: list[Rule] = [
    _r(r"^input_blocks\.0\.0\.(weight|bias)$", lambda m: KeyMap(f"unet.input_conv.{m[1]}")),
    _r(
        r"^input_blocks\.([1-9]\d*)\.(\d+)\.(.+)$", lambda m: KeyMap(_unet_block(f"unet.encoder.{int(m[1]) - 1}", m[3]))
    ),
    _r(r"^middle_block\.([02])\.(.+)$", lambda m: KeyMap(f"unet.middle.{int(m[1]) // 2}.res.{_inner_resblock(m[2])}")),
    _r(r"^middle_block\.1\.(.+)$", lambda m: KeyMap(f"unet.middle.0.attn.{m[1]}")),
    _r(r"^output_blocks\.(\d+)\.(\d+)\.(.+)$", lambda m: KeyMap(_unet_block(f"unet.decoder.{m[1]}", m[3]))),
    _r(r"^(time_embed|out)\.(\d+)\.(weight|bias)$", lambda m: KeyMap(f"unet.{m[1]}.{m[2]}.{m[3]}")),
    _r(r"^text_embedding\.(\d+)\.(weight|bias)$", lambda m: KeyMap(f"unet.cond_embed.{m[1]}.{m[2]}")),
    _r(
        r"^shape_encoder\.(fc1|fc2|fc3|fc_final)\.(weight|bias)$",
        lambda m: KeyMap(
            f"shape_encoder.{_FINE_ENCODER[m[1]]}.{m[2]}",
            reshape="conv1d_to_conv2d",
            permute="shape_map" if m[1] == "fc1" and m[2] == "weight" else None,
        ),
    ),
]


def map_key(network: str, key: str) -> KeyMap | None:
    """The pointuv side of one authors' key of `network`, or None if no rule covers it."""
    rules = COARSE_RULES if network.startswith("coarse") else FINE_RULES
    for pattern, fn in rules:
        m = pattern.match(key)
        if m:
            return fn(m)
    return None


# --------------------------------------------------------------------------- tensor transforms


def _column_order(kind: str, width: int) -> list[int]:
    """For each of our input columns, the authors' column it comes from."""
    if kind == "point_input":  # theirs [z_t 0:3, xyz 3:6, normal 6:9, f_g 9:]; ours [xyz, normal, z_t, f_g]
        if width < 9:
            raise AuthorsMappingError(f"a per-point input of {width} columns cannot hold [z_t, xyz, normal, ...]")
        return [3, 4, 5, 6, 7, 8, 0, 1, 2, *range(9, width)]
    if kind == "shape_map":  # theirs [position 0:3, normal 3:6, mask 6]; ours [normal, mask, coord]
        if width != 7:
            raise AuthorsMappingError(f"a shape map has 7 channels, this layer takes {width}")
        return [3, 4, 5, 6, 0, 1, 2]
    raise ValueError(f"unknown column permutation {kind!r}")


def to_ours(t: torch.Tensor, km: KeyMap) -> torch.Tensor:
    """Apply one key's transform authors -> pointuv (a new contiguous tensor)."""
    if km.permute is not None:
        t = t[:, _column_order(km.permute, t.shape[1])]
    if km.reshape != "copy" and t.dim() > 1:  # biases are the same on both sides
        if t.dim() != 3 or t.shape[-1] != 1:
            raise AuthorsMappingError(f"expected a Conv1d kernel of size 1, got shape {tuple(t.shape)}")
        t = t[..., None] if km.reshape == "conv1d_to_conv2d" else t[..., 0]
    return t.contiguous().clone()


def to_theirs(t: torch.Tensor, km: KeyMap) -> torch.Tensor:
    """The inverse of `to_ours`: pointuv -> authors."""
    if km.reshape != "copy" and t.dim() > 1:
        t = t[..., 0] if km.reshape == "conv1d_to_conv2d" else t[..., None]
    if km.permute is not None:
        order = _column_order(km.permute, t.shape[1])
        inverse = [0] * len(order)
        for ours_col, theirs_col in enumerate(order):
            inverse[theirs_col] = ours_col
        t = t[:, inverse]
    return t.contiguous().clone()


# --------------------------------------------------------------------------- whole state dicts


def _listing(label: str, items: list[str], limit: int = 8) -> str:
    shown = ", ".join(items[:limit]) + (f", ... ({len(items)} in all)" if len(items) > limit else "")
    return f"{label}: {shown}"


def authors_to_pointuv(
    state: Mapping[str, torch.Tensor], network: str, expected: Mapping[str, torch.Tensor], where: str
) -> dict[str, torch.Tensor]:
    """Map an authors' state dict onto a pointuv network's keys, strictly.

    Args:
        state: the authors' state dict (prefix already stripped), float tensors.
        network: which of their networks it is (`detect_network`).
        expected: the pointuv network's state dict (shapes only are read; a meta-device model's is fine).
        where: the file, for messages.
    Returns:
        {pointuv key: tensor} with exactly the keys of `expected`, in its order.
    Raises:
        AuthorsMappingError: listing every unmapped key, every pointuv key left without a tensor,
            every key mapped twice and every tensor whose shape differs after the transform.
    """
    out: dict[str, torch.Tensor] = {}
    unmapped, unexpected, twice, shapes = [], [], [], []
    tried: set[str] = set()
    for key, tensor in state.items():
        km = map_key(network, key)
        if km is None:
            unmapped.append(key)
            continue
        if km.ours not in expected:
            unexpected.append(f"{key} -> {km.ours}")
            continue
        if km.ours in tried:
            twice.append(f"{key} -> {km.ours}")
            continue
        tried.add(km.ours)
        want = tuple(expected[km.ours].shape)
        try:
            mapped = to_ours(tensor, km)
        except (AuthorsMappingError, IndexError) as e:
            shapes.append(f"{key} {tuple(tensor.shape)}: {e}")
            continue
        if tuple(mapped.shape) != want:
            shapes.append(
                f"{key} {tuple(tensor.shape)} -> {km.ours} {tuple(mapped.shape)}, the config's network has {want}"
            )
            continue
        out[km.ours] = mapped
    missing = [k for k in expected if k not in tried]
    problems = [
        _listing(label, items)
        for label, items in (
            ("keys no rule maps", unmapped),
            ("keys the config's network does not have", unexpected),
            ("keys mapped twice", twice),
            ("shape mismatches", shapes),
            ("pointuv keys left without a tensor", missing),
        )
        if items
    ]
    if problems:
        raise AuthorsMappingError(
            f"{where}: the authors' {network} network does not map onto the config's network; " + "; ".join(problems)
        )
    return {k: out[k] for k in expected}


def pointuv_to_authors(state: Mapping[str, torch.Tensor], network: str, where: str) -> dict[str, torch.Tensor]:
    """A pointuv state dict in the authors' layout: their keys, order, shapes and dtypes.

    Raises:
        AuthorsMappingError: pointuv keys with no authors' counterpart (e.g. the style projection
            of `coarse.style_projection: true`), authors' keys left without a tensor, or shapes
            that differ from their network's (a config that is not paper-sized).
    """
    out: dict[str, torch.Tensor] = {}
    used, missing, shapes = set(), [], []
    for key, shape, dtype in authors_layout(network):
        km = map_key(network, key)
        if km is None or km.ours not in state:
            missing.append(f"{key} (pointuv {km.ours if km else '?'})")
            continue
        used.add(km.ours)
        t = to_theirs(state[km.ours], km)
        if tuple(t.shape) != shape or str(t.dtype).removeprefix("torch.") != dtype:
            shapes.append(f"{km.ours} -> {key}: {tuple(t.shape)} {t.dtype}, theirs {shape} {dtype}")
            continue
        out[key] = t
    extra = [k for k in state if k not in used]
    problems = [
        _listing(label, items)
        for label, items in (
            ("pointuv keys with no counterpart in their network", extra),
            ("their keys left without a tensor", missing),
            ("shape or dtype mismatches", shapes),
        )
        if items
    ]
    if problems:
        raise AuthorsMappingError(f"{where}: does not map onto the authors' {network} network; " + "; ".join(problems))
    return out
