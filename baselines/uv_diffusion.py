"""Plain 2D diffusion in UV space: the fine-stage U-Net with no coarse stage.

The paper's "2D Diffusion" comparison (Fig. 1c) and its ablation "w/o coarse stage"
(Table 2): the texture is diffused directly in the atlas, conditioned only on the shape map
[normal, mask, coord]. It is Point-UV's fine stage (`pointuv.stages.fine`: x0 prediction,
cosine schedule, Chen 2023 input scaling, rendering loss) with `fine.use_coarse = false` and
`fine.use_smooth = false`, so this class is `PointUV` restricted to that one stage. The two
condition flags are forced here, not left to the config, so the method is what its name says
whatever the YAML's `fine` section holds (every other `fine.*` field applies as for Point-UV).
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from pointuv.config import Config, apply_overrides
from pointuv.data.shape import PreparedShape
from pointuv.methods.base import NoOptions
from pointuv.methods.pointuv import PointUV
from pointuv.models.unet import FineUNet
from pointuv.stages.fine import sample_fine

STAGE = "fine"
WITHOUT_COARSE = {"fine.use_coarse": False, "fine.use_smooth": False}


class UVDiffusion(PointUV):
    Config = NoOptions
    SAMPLING_KNOBS = ("sample_steps", "sampler")

    def __init__(self, cfg: Config, name: str | None = None):
        super().__init__(apply_overrides(cfg, WITHOUT_COARSE), name)

    def stages(self) -> list[str]:
        return [STAGE]

    @torch.no_grad()
    def sample(
        self,
        models: dict[str, nn.Module],
        shapes: Sequence[PreparedShape],
        seeds: Sequence[int],
        progress: bool = False,
        sample_steps: int | None = None,
        sampler: str | None = None,
    ) -> list[torch.Tensor]:
        """Fine-stage sampling from noise with the shape map as the only condition.

        Args:
            models: {"fine": FineUNet} (EMA weights).
            seeds: B ints; texture i depends only on (shapes[i], seeds[i]).
            sample_steps: reverse steps (default fine.diffusion.sample_steps; fewer respaces).
            sampler: "ancestral" (default fine.diffusion.sampler) or "ddim".

        Returns:
            B tensors (3, R_i, R_i) float32 in [0, 1].
        """
        net = self.network(models, STAGE)
        if not isinstance(net, FineUNet) or net.use_coarse or net.use_smooth:
            raise TypeError(
                f"{self.variant}: stage {STAGE!r} expects a FineUNet without coarse / smooth inputs, "
                f"got {_describe(net)}"
            )
        return sample_fine(
            net, shapes, None, None, seeds, self.cfg.fine, sample_steps=sample_steps, sampler=sampler, progress=progress
        )


def _describe(net: nn.Module) -> str:
    flags = [f for f in ("use_coarse", "use_smooth") if getattr(net, f, False)]
    return type(net).__name__ + (f" with {' and '.join(flags)}" if flags else "")
