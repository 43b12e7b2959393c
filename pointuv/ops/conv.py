"""The 3x3x3 voxel convolution of PVConv on the CPU, with a backward pass built from forward
convolutions.

On CPU float32 PyTorch's own backward of a small-batch 3D convolution (the mkldnn and the
native paths alike) is 5-15x slower than its forward at PVCNN's sizes (B = 1-4, 8-128
channels, 4^3-32^3 voxels): profiled, it was 60-70 % of a toy coarse training step. Both
gradients are themselves convolutions, which oneDNN's forward kernel computes fast:

- dL/dx = conv(dL/dy, W flipped in space, in/out channels swapped), same padding (stride 1);
- dL/dW = conv over the batch-and-channel-swapped input, with dL/dy as the kernel:
  dW[o, i, a, b, c] = sum_{n, p} x_pad[n, i, p + (a, b, c)] dy[n, o, p], which is a
  convolution of x^T (C_in, B, r+2, r+2, r+2) with dy^T (C_out, B, r, r, r) giving
  (C_in, C_out, 3, 3, 3);
- dL/db = sum of dL/dy over batch and voxels.

The result is the same gradient as autograd's up to float32 summation order (tested against
it in tests/pointuv/ops/test_pvcnn_ops.py); it is deterministic (no atomics; the same inputs give the same
bits).
"""

from __future__ import annotations

import torch

_UNIT = (1, 1, 1)


def _mkldnn_conv(
    x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None, padding: tuple[int, int, int]
) -> torch.Tensor:
    return torch.mkldnn_convolution(x, w, b, padding, _UNIT, _UNIT, 1)


class _VoxelConv3dFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, padding: int) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        ctx.padding = padding
        ctx.has_bias = bias is not None
        pad = (padding,) * 3
        return _mkldnn_conv(x.contiguous(), weight.contiguous(), None if bias is None else bias.contiguous(), pad)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        x, weight = ctx.saved_tensors
        k = weight.shape[2]
        p = ctx.padding
        g = grad_out.contiguous()
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            w_t = weight.flip(2, 3, 4).transpose(0, 1).contiguous()
            grad_x = _mkldnn_conv(g, w_t, None, (k - 1 - p,) * 3)
        if ctx.needs_input_grad[1]:
            x_t = x.transpose(0, 1).contiguous()  # (C_in, B, D, H, W): the batch becomes channels
            g_t = g.transpose(0, 1).contiguous()  # (C_out, B, D', H', W'): dy as the kernel
            grad_w = _mkldnn_conv(x_t, g_t, None, (p,) * 3).transpose(0, 1).contiguous()
        if ctx.has_bias and ctx.needs_input_grad[2]:
            grad_b = g.sum(dim=(0, 2, 3, 4))
        return grad_x, grad_w, grad_b, None


def fast_path_available(x: torch.Tensor, weight: torch.Tensor, stride, dilation, groups: int, padding) -> bool:
    """Whether `voxel_conv3d` applies: CPU float32 with oneDNN, cubic odd kernel, stride 1,
    dilation 1, one group, symmetric 'same' padding."""
    if x.device.type != "cpu" or x.dtype != torch.float32 or weight.dtype != torch.float32:
        return False
    if not (torch.backends.mkldnn.is_available() and torch.backends.mkldnn.enabled):
        return False
    k = weight.shape[2:]
    if len(set(k)) != 1 or k[0] % 2 == 0:
        return False
    pad = tuple(padding) if not isinstance(padding, (int, str)) else padding
    return tuple(stride) == _UNIT and tuple(dilation) == _UNIT and groups == 1 and pad in ((k[0] // 2,) * 3, k[0] // 2)


def voxel_conv3d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """'Same' 3D convolution (stride 1) with the fast CPU backward.

    Args:
        x: (B, C_in, D, H, W) float32 on the CPU.
        weight: (C_out, C_in, k, k, k) float32, k odd; bias: (C_out,) or None.
    Returns:
        (B, C_out, D, H, W) float32, differentiable in x, weight and bias.
    """
    return _VoxelConv3dFunction.apply(x, weight, bias, weight.shape[2] // 2)
