"""Exponential moving average of a network's weights (paper: EMA rate 0.9995, all experiments).

The EMA copy is what sampling uses. Its `state_dict()` has exactly the network's keys, so it
loads straight into a freshly built network of the same stage.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from pointuv.errors import SettingError


class EMA:
    """theta_ema <- decay * theta_ema + (1 - decay) * theta after every optimiser step.

    Floating-point parameters and buffers are averaged; integer buffers (counters) are copied.

    Args:
        model: the network being trained (unwrapped, not a DDP wrapper).
        decay: in [0, 1); 0 makes the EMA a copy of the latest weights.
    """

    def __init__(self, model: nn.Module, decay: float):
        if not 0.0 <= decay < 1.0:
            raise SettingError(f"ema_decay={decay} must be in [0, 1)")
        self.decay = float(decay)
        self.module = copy.deepcopy(model).eval().requires_grad_(False)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        ema_state = self.module.state_dict()
        avg_ema, avg_new = [], []
        for name, value in model.state_dict().items():
            target = ema_state[name]
            if target.is_floating_point():
                avg_ema.append(target)
                avg_new.append(value.detach())
            else:
                target.copy_(value)
        if avg_ema:
            # lerp(a, b, w) = a + w (b - a) = decay * a + (1 - decay) * b
            torch._foreach_lerp_(avg_ema, avg_new, 1.0 - self.decay)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self.module.state_dict()

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.module.load_state_dict(state)
