"""Arithmetic of the sampling denoiser: float32 (the default), bf16 autocast, TF32 on CUDA.

`bench.precision` ("fp32" | "bf16") and `bench.tf32` select it; `numerics(device, ...)` is the
context a denoiser call runs in. Both default to plain float32 on every device: a CUDA run
samples with the same arithmetic as a CPU run unless the config says otherwise (TF32 is then
off for cuBLAS and cuDNN alike, where PyTorch's own default allows it for convolutions).
TF32 exists only on CUDA (Ampere and later); on a CPU `tf32` changes nothing. Their effect on
FID / KID is measured in docs/scale.md.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

import torch

from pointuv.errors import SettingError

PRECISIONS = ("fp32", "bf16")


def check_precision(precision: str, tf32: bool) -> None:
    """Raises SettingError naming the setting when `precision` is not one of PRECISIONS."""
    if precision not in PRECISIONS:
        raise SettingError(f"bench.precision={precision!r}: expected one of {', '.join(PRECISIONS)}")
    if not isinstance(tf32, bool):
        raise SettingError(f"bench.tf32={tf32!r}: expected true or false")


def non_default(precision: str, tf32: bool) -> dict:
    """The settings that differ from plain float32 (what a sample set's fingerprint adds)."""
    out = {}
    if precision != "fp32":
        out["precision"] = precision
    if tf32:
        out["tf32"] = True
    return out


@contextlib.contextmanager
def numerics(device: torch.device | str, precision: str = "fp32", tf32: bool = False) -> Iterator[None]:
    """Run a block with bf16 autocast (precision "bf16") and TF32 allowed or not on CUDA;
    the previous TF32 flags are restored afterwards."""
    check_precision(precision, tf32)
    device = torch.device(device)
    flags = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = tf32
        torch.backends.cudnn.allow_tf32 = tf32
    try:
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
            yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = flags
