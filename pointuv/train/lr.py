"""Learning-rate schedule: cyclic cosine annealing with warm restarts (SGDR, Loshchilov & Hutter 2016).

The paper schedules its lr 2e-4 "by cyclic cosine annealing"; the authors' code builds such a
scheduler but never steps it, so their lr stayed constant. Here it is stepped once per optimiser
step. The lr is a pure function of the step (`cyclic_cosine_lr`), so resuming at step s gives
exactly the lr an uninterrupted run has at step s.
"""

from __future__ import annotations

import math

import torch
from torch.optim.lr_scheduler import LRScheduler

from pointuv.errors import SettingError


def cyclic_cosine_lr(step: int, lr: float, min_lr: float, cycle_steps: int, warmup_steps: int = 0) -> float:
    """lr used by optimiser step `step` (0-based).

    Warm-up: lr * (step + 1) / warmup_steps for step < warmup_steps. Then, with
    s = step - warmup_steps, lr_s = min_lr + (lr - min_lr) * (1 + cos(pi * (s mod P) / P)) / 2
    with P = cycle_steps: lr at the start of every cycle, approaching min_lr at its end, and
    restarting at lr (SGDR with T_mult = 1).
    """
    if cycle_steps < 1:
        raise SettingError(f"cosine_cycle_steps={cycle_steps} must be >= 1")
    if warmup_steps < 0:
        raise SettingError(f"warmup_steps={warmup_steps} must be >= 0")
    if step < warmup_steps:
        return lr * (step + 1) / warmup_steps
    phase = ((step - warmup_steps) % cycle_steps) / cycle_steps
    return min_lr + (lr - min_lr) * 0.5 * (1.0 + math.cos(math.pi * phase))


class CyclicCosineLR(LRScheduler):
    """`torch.optim` scheduler for `cyclic_cosine_lr`; `step()` after every `optimizer.step()`.

    `last_epoch` counts optimiser steps taken; the lr set on the optimiser is the one the next
    step uses. Every param group gets the same factor of its initial lr relative to `lr`.
    """

    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        cycle_steps: int,
        min_lr: float = 0.0,
        warmup_steps: int = 0,
        last_epoch: int = -1,
    ):
        self.cycle_steps = int(cycle_steps)
        self.min_lr = float(min_lr)
        self.warmup_steps = int(warmup_steps)
        cyclic_cosine_lr(0, 1.0, 0.0, self.cycle_steps, self.warmup_steps)  # validates
        super().__init__(optimizer, last_epoch)

    def get_lr(self) -> list[float]:
        step = max(self.last_epoch, 0)
        return [
            cyclic_cosine_lr(step, base, min(self.min_lr, base), self.cycle_steps, self.warmup_steps)
            for base in self.base_lrs
        ]
