"""Tolerances for tests that compare two *different* computations of the same quantity.

A stacked batch against one call per item, a fused op against its loop, our network against a
reference implementation, a gradient against another way of computing it: both sides are exact
in real arithmetic and differ in floating point by rounding alone, because they sum the same terms
in another order. The order is not ours to fix: it follows the CPU's vector width
(`ATEN_CPU_CAPABILITY`), oneDNN's and the BLAS's kernel choice for the shapes at hand, and the
thread count. A tolerance read off the noise on one machine (`atol=1e-5`) fails on another; this
module derives it from float error instead, relative to the output's scale.

The model (Higham, *Accuracy and Stability of Numerical Algorithms*, 2nd ed., ch. 3-4): a sum of
`n` terms of magnitude at most `s` carries a rounding error of at most about `n * u * s`
(`u = eps / 2`) in the worst case, and of about `sqrt(n) * u * s` for the errors of random sign that
blocked and vectorised kernels show; two orders differ by at most the sum of their errors. A chain
of `depth` such reductions (the layers of a network, the network calls of a sampler) passes each
stage's error on to the next; normalised layers neither amplify nor damp it much, and the stages'
roundings are independent, so they add like one sum of `terms * depth` terms. Hence

    atol = safety * eps * sqrt(terms * depth) * scale,    scale = max |reference|,

with `eps` the machine epsilon of the compared dtype (2**-23 for float32), `terms` the number of
products summed into one output element by the widest reduction on the path (a convolution's
`C_in * k**3`, a pooling's number of points), `depth` the number of chained reductions and `safety`
(default 8) covering the factor 2 of two orders, activations somewhat larger than the output and
the gap between the random-sign estimate and the observed tail. A comparison whose two sides are
the *same* computation (same seed, same batch composition, same process count) asserts bit
identity instead and does not come here.

`make test-numeric` runs every test that uses this module (pytest marker `numeric`) under each
`ATEN_CPU_CAPABILITY` the CPU supports and one and two threads, and checks that each tolerance
stays at least 10x above the largest error seen (tests/numeric_margins.py). With
`POINTUV_NUMERIC_LOG=FILE` set, every comparison appends one JSON line to FILE (test, what, max
error, tolerance) for that check.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np
import torch

DEFAULT_SAFETY = 8.0
EPS32 = float(np.finfo(np.float32).eps)  # 2**-23


def _as_float64(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().to("cpu", torch.float64).numpy()
    return np.asarray(x, dtype=np.float64)


def _eps(x) -> float:
    if isinstance(x, torch.Tensor):
        return float(torch.finfo(x.dtype).eps) if x.dtype.is_floating_point else float(torch.finfo(torch.float32).eps)
    dt = np.asarray(x).dtype
    return float(np.finfo(dt).eps) if np.issubdtype(dt, np.floating) else float(np.finfo(np.float32).eps)


_NORM_LAYERS = {"GroupNorm", "LayerNorm", "BatchNorm1d", "BatchNorm2d", "BatchNorm3d"}


def layer_stats(net: torch.nn.Module) -> tuple[int, int]:
    """(widest fan-in, number of weight layers) of a network: the `terms` and an upper bound on the
    `depth` of `float_tolerance` for its forward pass. A weight layer is a module holding a `weight` of
    two or more dimensions; its fan-in is that weight's size per output channel (`C_in * k**d` for a
    convolution, `in_features` for a linear layer). Every weight layer and every normalisation layer
    counts as one stage (a normalisation divides by a reduced statistic)."""
    fan_in, n = 1, 0
    for m in net.modules():
        w = dict(m.named_parameters(recurse=False)).get("weight")  # also in TorchScript modules
        if w is not None and w.dim() >= 2:
            fan_in, n = max(fan_in, w[0].numel()), n + 1
        elif getattr(m, "original_name", type(m).__name__) in _NORM_LAYERS:
            n += 1
    return fan_in, max(n, 1)


def float_tolerance(
    reference,
    terms: int,
    depth: int = 1,
    safety: float = DEFAULT_SAFETY,
    eps: float | None = None,
    scale: float | None = None,
) -> float:
    """Absolute tolerance for `reference` (tensor or array, any shape) computed in another order.

    terms: products summed into one output element by the widest reduction (>= 1); depth: chained
    reductions (>= 1); eps: machine epsilon, by default that of `reference`'s dtype (float32's for
    integer input); scale: the magnitude of the summed terms where cancellation leaves the output
    below them (a gradient summing products of random sign), by default max|reference|. Returns
    `safety * eps * sqrt(terms * depth) * scale`: zero only for an all-zero reference."""
    if terms < 1 or depth < 1:
        raise ValueError(f"terms and depth must be >= 1, got {terms}, {depth}")
    if scale is None:
        scale = float(np.abs(_as_float64(reference)).max(initial=0.0))
    return safety * (eps if eps is not None else _eps(reference)) * math.sqrt(terms * depth) * scale


def assert_float_close(
    actual,
    reference,
    *,
    terms: int,
    depth: int = 1,
    safety: float = DEFAULT_SAFETY,
    eps: float | None = None,
    scale: float | None = None,
    what: str = "",
) -> float:
    """Assert `max|actual - reference| <= float_tolerance(reference, terms, depth, safety, eps)`.

    Both of one shape (tensors or arrays); `reference` gives the scale and, unless `eps` is given, the
    rounding allowed for: by default the coarser of the two dtypes' (pass `eps=EPS32` when both were
    cast to float64 after a float32 computation). Returns the largest error, after logging it (see the
    module docstring)."""
    a, r = _as_float64(actual), _as_float64(reference)
    if a.shape != r.shape:
        raise AssertionError(f"{what}: shapes differ, {a.shape} vs {r.shape}")
    err = float(np.abs(a - r).max(initial=0.0))
    tol = float_tolerance(
        reference, terms, depth, safety, eps if eps is not None else max(_eps(actual), _eps(reference)), scale
    )
    log = os.environ.get("POINTUV_NUMERIC_LOG")
    if log:
        test = os.environ.get("PYTEST_CURRENT_TEST", "?").split(" ")[0]
        with open(log, "a") as fh:
            fh.write(json.dumps({"test": test, "what": what, "err": err, "tol": tol}) + "\n")
    assert np.isfinite(a).all() and err <= tol, (
        f"{what}: max |diff| {err:.3g} > {tol:.3g} (= {safety:g} eps x sqrt({terms} terms x depth {depth}) x scale)"
    )
    return err


__all__ = ["DEFAULT_SAFETY", "EPS32", "layer_stats", "float_tolerance", "assert_float_close"]
