"""Sampling arithmetic options (`pointuv.precision`): validation, fingerprint fields, the
autocast context and the TF32 flags it restores."""

from __future__ import annotations

import pytest
import torch

from pointuv.config import load_config
from pointuv.precision import check_precision, non_default, numerics


def test_defaults_are_float32_on_every_device():
    for path in ("configs/toy.yaml", "configs/micro.yaml", "configs/paper/chair.yaml"):
        b = load_config(path).bench
        assert (b.precision, b.tf32) == ("fp32", False), path
    assert non_default("fp32", False) == {}
    assert non_default("bf16", True) == {"precision": "bf16", "tf32": True}


def test_bad_precision_is_refused():
    with pytest.raises(ValueError, match=r"bench.precision='fp16': expected one of fp32, bf16"):
        check_precision("fp16", False)
    with pytest.raises(ValueError, match=r"bench.precision='half'"):
        with numerics("cpu", "half"):
            pass


def test_numerics_autocasts_matmuls_and_restores_flags():
    a, b = torch.randn(8, 8), torch.randn(8, 8)
    flags = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)
    with numerics("cpu"):
        assert (a @ b).dtype == torch.float32
    with numerics("cpu", "bf16"):
        out = a @ b
        assert out.dtype == torch.bfloat16
    assert torch.allclose(out.float(), a @ b, rtol=0.05, atol=0.1)  # bf16 keeps ~3 significant digits
    ref = a @ b
    with numerics("cpu", "fp32", tf32=True):  # TF32 is CUDA-only: a CPU is unchanged
        assert torch.equal(a @ b, ref)
    assert (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32) == flags
