"""Global pooling over texels of a linear per-texel layer, without the (B, O, N) map in backward.

Both shape encoders (`models.unet.ShapeEncoder`, `models.coarse.ShapeEncoder`) end with a 1x1
convolution C -> O over all N = R x R texels whose output is only ever pooled over the texels.
Written directly, autograd keeps the (B, O, N) output for the pool's backward and runs the
convolution's backward over every texel, although the max pool's gradient reaches one texel per
output channel and the mean pool's is a constant. These functions compute the same values and
the same gradients from the (B, C, N) input alone:

    max_n (W h_n + b) = W h_{n*} + b,   n* = argmax_n (W h_n + b)   (found without gradients)
    mean_n (W h_n + b) = W mean_n(h_n) + b

Ties: `torch.amax` splits the gradient evenly among texels that reach the maximum exactly;
here it goes to the first of them. The parameter gradients are the same whenever tied texels
carry the same input features, which is how ties arise in a shape map (every texel outside the
charts is 0). The values agree with the direct computation up to float32 summation order
(tests/pointuv/models/test_texel_pool.py checks values and all gradients against it), and each sample's value
does not depend on the other samples in its batch (products are summed per sample, not by BLAS).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def max_of_linear(h: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """max over texels of the 1x1 convolution `weight`, `bias` applied to h.

    Args:
        h: (B, C, N) float features per texel.
        weight: (O, C) or (O, C, 1, 1) float.
        bias: (O,) float or None.

    Returns:
        (B, O), equal to `F.conv1d(h, weight.view(O, C, 1), bias).amax(dim=2)`.
    """
    w = weight.reshape(weight.shape[0], -1)
    with torch.no_grad():
        n_star = F.conv1d(h, w[:, :, None], bias).argmax(dim=2)  # (B, O)
    at_max = h.gather(2, n_star[:, None, :].expand(-1, h.shape[1], -1))  # (B, C, O): h at each channel's argmax
    out = (at_max * w.t()[None]).sum(dim=1)
    return out if bias is None else out + bias


def mean_of_linear(h: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """Mean over texels of the 1x1 convolution `weight`, `bias` applied to h: (B, C, N) -> (B, O)."""
    w = weight.reshape(weight.shape[0], -1)
    return linear_per_sample(h.mean(dim=2), w, bias)


def linear_per_sample(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """`F.linear` for the small (B, C) x (O, C) products here, summed per sample.

    A BLAS matrix product may sum each row in an order that depends on how many rows it gets,
    so a shape's code would depend on the batch it is sampled in; this product does not.
    Args: x (B, C) float, weight (O, C), bias (O,) or None. Returns (B, O).
    """
    out = (x[:, None, :] * weight[None]).sum(dim=2)
    return out if bias is None else out + bias
