"""The shift-tolerant AlexNet trunk of ST-LPIPS (Ghildyal & Liu, ECCV 2022), built offline.

ST-LPIPS is LPIPS (v0.1 input scaling, unit-normalised features of five ReLU taps, one linear
1 x 1 head per tap, spatial mean) on an anti-aliased AlexNet, with trunk and heads of its own
trained with the same human 2AFC judgements (BAPPS) as LPIPS' heads. What differs from
torchvision's AlexNet, and why its distances move less when an image shifts by a pixel:

    * the first convolution has stride 1 (11 x 11, padding 2; AlexNet's has 4) and is followed
      by a blur-then-subsample (`BlurDownsample`), so every tap has twice AlexNet's side;
    * the max-pools keep their 3 x 3 window at stride 1 (max then blur-subsample);
    * the trunk and the heads are its own trained weights, not torchvision's ImageNet AlexNet.

Layer order, with the tap at the end of each slice (the index is the key in the weights file):

    slice1: 0 conv 3->64 k11 s1 p2, 1 blur-down, 2 ReLU
    slice2: 3 max-pool k3 s1, 4 blur-down, 5 conv 64->192 k5 p2, 6 ReLU
    slice3: 7 max-pool k3 s1, 8 blur-down, 9 conv 192->384 k3 p1, 10 ReLU
    slice4: 11 conv 384->256 k3 p1, 12 ReLU
    slice5: 13 conv 256->256 k3 p1, 14 ReLU

The weights are the `stlpips-pytorch` 0.0.2 wheel's `weights/vST0.0/alex_shift_tolerant.pth`
(BSD-2-Clause), checked by sha256 (`eval.lpips_weights.st_alex_weights_path`). This module only
builds the network and maps that file onto it; it never imports the wheel's code.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import nn

from pointuv.errors import PointUVError

ST_ALEX_CHANNELS = (64, 192, 384, 256, 256)  # channels of the five taps
BLUR_TAPS = (1.0, 2.0, 1.0)  # binomial 3-tap filter of the blur-subsample steps
BLUR_PAD = 2  # reflection padding on each side before the blur (the trained network's)


class STWeightsError(PointUVError, ValueError):
    """A state dict that is not the ST-LPIPS AlexNet file's."""


class BlurDownsample(nn.Module):
    """Anti-aliased stride-2 subsampling: reflect-pad by 2, depthwise 3 x 3 binomial blur
    ([1, 2, 1] outer [1, 2, 1] / 16), keep every second pixel.

    (N, C, H, W) float, H, W >= 3 -> (N, C, floor((H + 1) / 2) + 1, floor((W + 1) / 2) + 1), same dtype. The
    filter is a buffer (`filt`, (C, 1, 3, 3)) so the weights file's copy is loaded with the rest
    (it must be the binomial one: `load_st_lpips`).
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.register_buffer("filt", binomial_filter(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.pad(x, (BLUR_PAD,) * 4, mode="reflect")
        return F.conv2d(x, self.filt, stride=2, groups=x.shape[1])


def binomial_filter(channels: int) -> torch.Tensor:
    """(channels, 1, 3, 3) float32: [1, 2, 1] outer [1, 2, 1] / 16 for every channel."""
    taps = torch.tensor(BLUR_TAPS)
    return (torch.outer(taps, taps) / taps.sum() ** 2).expand(channels, 1, 3, 3).clone()


def _slice(layers: dict[int, nn.Module]) -> nn.Sequential:
    return nn.Sequential(OrderedDict((str(i), m) for i, m in layers.items()))


class ShiftTolerantAlexNet(nn.Module):
    """The five-tap ST-LPIPS AlexNet trunk (layer table in the module docstring).

    forward: (N, 3, H, W) float32, already scaled by LPIPS' input layer (H, W >= 21, the least
    that every reflection padding fits) -> list of the five ReLU taps, (N, C_k, H_k, W_k) with
    C_k = `ST_ALEX_CHANNELS`; for a 64 x 64 input the sides are 30, 15, 8, 8, 8, for 512 x 512
    254, 127, 64, 64, 64.
    """

    def __init__(self) -> None:
        super().__init__()
        self.slice1 = _slice({0: nn.Conv2d(3, 64, 11, stride=1, padding=2), 1: BlurDownsample(64), 2: nn.ReLU()})
        self.slice2 = _slice(
            {3: nn.MaxPool2d(3, stride=1), 4: BlurDownsample(64), 5: nn.Conv2d(64, 192, 5, padding=2), 6: nn.ReLU()}
        )
        self.slice3 = _slice(
            {7: nn.MaxPool2d(3, stride=1), 8: BlurDownsample(192), 9: nn.Conv2d(192, 384, 3, padding=1), 10: nn.ReLU()}
        )
        self.slice4 = _slice({11: nn.Conv2d(384, 256, 3, padding=1), 12: nn.ReLU()})
        self.slice5 = _slice({13: nn.Conv2d(256, 256, 3, padding=1), 14: nn.ReLU()})

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        taps = []
        for s in (self.slice1, self.slice2, self.slice3, self.slice4, self.slice5):
            x = s(x)
            taps.append(x)
        return taps


def load_st_lpips(lpips_net: nn.Module, state_dict: dict[str, torch.Tensor]) -> None:
    """Copy the ST-LPIPS file's weights into an `lpips.LPIPS` whose `net` is a
    `ShiftTolerantAlexNet`: trunk (`net.slice<k>.<i>.*`, blur filters included), input scaling
    (`scaling_layer.*`) and heads (`lin<k>.model.1.weight`, which `lpips.LPIPS` also names
    `lins.<k>.*`). Every tensor of the network must come from the file and every tensor of the
    file must be used.

    Raises:
        STWeightsError: a key missing on either side, a shape that differs, or a blur filter that
            is not the binomial one `BlurDownsample` computes.
    """
    mapped, used = {}, set()
    for key, ours in lpips_net.state_dict().items():
        src = key
        if key.startswith("lins."):
            k, rest = key.split(".", 2)[1:]
            src = f"lin{k}.{rest}"
        if src not in state_dict:
            raise STWeightsError(f"ST-LPIPS state dict has no {src!r}: not the ST-LPIPS AlexNet file")
        if state_dict[src].shape != ours.shape:
            raise STWeightsError(
                f"ST-LPIPS {src!r} has shape {tuple(state_dict[src].shape)}, expected {tuple(ours.shape)}"
            )
        if key.endswith(".filt") and not torch.equal(state_dict[src], binomial_filter(ours.shape[0])):
            raise STWeightsError(f"ST-LPIPS {src!r} is not the binomial 3 x 3 blur this network applies")
        mapped[key] = state_dict[src]
        used.add(src)
    unused = sorted(set(state_dict) - used)
    if unused:
        raise STWeightsError(f"ST-LPIPS state dict has keys this network does not have: {', '.join(unused[:5])}")
    lpips_net.load_state_dict(mapped)
