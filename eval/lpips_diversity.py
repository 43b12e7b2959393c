"""LPIPS diversity (paper Fig. 8 and Table 3): how different a method's textures of one mesh are.

For each mesh, S generated textures (paper: 5) are rendered with the same protocol views; the
mesh's score is the mean LPIPS over all S(S-1)/2 pairs and all views; the reported number is the
mean over meshes (per-mesh values are kept). Renders are compared as the 8-bit images the
protocol produces, at full resolution, background included (it is the same in every sample).

The LPIPS network is the protocol's `lpips_trunk` (docs/protocol.md, "LPIPS"), its weights
file found and checked by `eval.lpips_weights`:

    "alexnet"  the paper's LPIPS: the `lpips` package's v0.1 linear heads on torchvision's ImageNet
               AlexNet trunk (the wheel ships only the heads).
    "st-alex"  shift-tolerant LPIPS (`eval.st_alexnet`): its own trained anti-aliased AlexNet and
               heads, all from the `stlpips-pytorch` 0.0.2 wheel's file (the wheel's code is
               never imported). Calibrated, but not the paper's metric: every output says so
               (`eval.schema.LPIPS_ST_NOTE`).
    "random"   the v0.1 heads on a seeded random AlexNet trunk: uncalibrated, for tests; every
               output says "LPIPS uncalibrated (random trunk)".

Nothing is ever downloaded: every network is built with a random trunk first (which never
triggers a download) and the weights, when used, are loaded with `weights_only=True`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from itertools import combinations
from pathlib import Path

import lpips
import numpy as np
import torch

from eval.bootstrap import Interval
from eval.lpips_weights import LPIPS_TRUNKS, LPIPSWeightsError, network_weights_path, sha256_of
from eval.schema import lpips_note
from eval.st_alexnet import ShiftTolerantAlexNet, STWeightsError, load_st_lpips
from pointuv.errors import InputDataError

TRUNKS = LPIPS_TRUNKS  # ("alexnet", "st-alex", "random")


def load_trunk(net: torch.nn.Module, state_dict: dict[str, torch.Tensor]) -> None:
    """Copy torchvision AlexNet `features.<i>.*` weights into lpips' `slice<k>.<i>.*` trunk."""
    mapped = {}
    for key in net.state_dict():
        _, index, param = key.split(".")
        src = f"features.{index}.{param}"
        if src not in state_dict:
            raise LPIPSWeightsError(f"AlexNet state dict has no {src!r}: not a torchvision AlexNet file")
        mapped[key] = state_dict[src]
    net.load_state_dict(mapped)


@dataclass
class LPIPSModel:
    """An `lpips.LPIPS` network and which one it is.

    Attributes:
        net: the lpips module (eval mode, CPU); for "st-alex" its `net` is a
            `eval.st_alexnet.ShiftTolerantAlexNet` and every weight is the ST-LPIPS file's.
        trunk: "alexnet" (the paper's), "st-alex" (calibrated, not the paper's) or "random".
        trunk_sha256: of the weights file, None for the random trunk.
    """

    net: torch.nn.Module
    trunk: str
    trunk_sha256: str | None = None

    @property
    def calibrated(self) -> bool:
        return self.trunk != "random"

    @property
    def note(self) -> str | None:
        return lpips_note(self.trunk)

    def features(self, images: torch.Tensor) -> list[torch.Tensor]:
        """Unit-normalised trunk features of uint8 images (N, 3, H, W): one tensor per layer."""
        x = images.to(torch.float32) / 255.0 * 2.0 - 1.0
        with torch.inference_mode():
            outs = self.net.net.forward(self.net.scaling_layer(x))
            return [lpips.normalize_tensor(o) for o in outs]

    def distance(self, fa: list[torch.Tensor], fb: list[torch.Tensor]) -> torch.Tensor:
        """LPIPS between aligned feature lists (as `lpips.LPIPS.forward`): (N,) float32."""
        with torch.inference_mode():
            total = 0.0
            for lin, a, b in zip(self.net.lins, fa, fb):
                total = total + lpips.spatial_average(lin((a - b) ** 2), keepdim=False).reshape(-1)
            return total

    def pairwise(self, images: torch.Tensor) -> np.ndarray:
        """(S, S) float64 LPIPS between every pair of S uint8 images (S, 3, H, W); 0 diagonal."""
        feats = self.features(images)
        s = len(images)
        out = np.zeros((s, s))
        for i, j in combinations(range(s), 2):
            d = float(self.distance([f[i : i + 1] for f in feats], [f[j : j + 1] for f in feats])[0])
            out[i, j] = out[j, i] = d
        return out


def build_lpips(trunk: str = "alexnet", weights_path: str | Path | None = None, seed: int = 0) -> LPIPSModel:
    """An LPIPS network, offline.

    Args:
        trunk: "alexnet" (the paper's: lpips v0.1 heads on torchvision's ImageNet AlexNet, whose
            file must exist), "st-alex" (shift-tolerant LPIPS from the pinned wheel's file) or
            "random" (v0.1 heads on a seeded random trunk; uncalibrated).
        weights_path: explicit weights file of that network (see `network_weights_path`).
        seed: seeds the random trunk.

    Raises:
        LPIPSWeightsError: the network's file is missing, wrong, or does not fit the network.
    """
    path = network_weights_path(trunk, weights_path)
    with torch.random.fork_rng(devices=[]), warnings.catch_warnings():
        torch.manual_seed(seed)
        warnings.simplefilter("ignore", UserWarning)  # torchvision's `pretrained=` deprecation notice
        # st-alex: every weight comes from its file, so lpips' own heads are not read
        net = lpips.LPIPS(net="alex", version="0.1", pretrained=trunk != "st-alex", pnet_rand=True, verbose=False)
    if path is None:
        return LPIPSModel(net=net.eval(), trunk=trunk)
    state = torch.load(path, map_location="cpu", weights_only=True)
    if trunk == "st-alex":
        net.net = ShiftTolerantAlexNet()
        try:
            load_st_lpips(net, state)
        except STWeightsError as e:
            raise LPIPSWeightsError(f"{path}: {e}") from None
    else:
        load_trunk(net.net, state)
    return LPIPSModel(net=net.eval(), trunk=trunk, trunk_sha256=sha256_of(path))


@dataclass
class LPIPSResult:
    """Mean pairwise LPIPS diversity over meshes.

    Attributes:
        mean: mean over meshes of each mesh's mean pairwise LPIPS.
        per_mesh: shape id -> that mesh's mean over pairs and views.
        samples, views: textures per mesh, views per texture.
        trunk, calibrated, trunk_sha256: the LPIPS network used ("alexnet", "st-alex", "random").
        interval: bootstrap over meshes of the mean (None without bootstrap).
        protocol: {"name", "checksum", "spec"} of the protocol the renders follow.
        notes: e.g. "LPIPS uncalibrated (random trunk)" (`lpips_note`).
    """

    mean: float
    per_mesh: dict[str, float]
    samples: int
    views: int
    trunk: str
    calibrated: bool
    trunk_sha256: str | None = None
    interval: Interval | None = None
    protocol: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def n_meshes(self) -> int:
        return len(self.per_mesh)

    def to_json(self) -> dict:
        iv = self.interval
        return {
            "protocol": self.protocol,
            "mean": {
                "value": self.mean,
                "ci_low": iv.low if iv else None,
                "ci_high": iv.high if iv else None,
                "bootstrap": iv.n_boot if iv else 0,
            },
            "bootstrap": iv.to_json() if iv else None,
            "per_shape": dict(self.per_mesh),
            "samples": self.samples,
            "views": self.views,
            "n_meshes": self.n_meshes,
            "trunk": self.trunk,
            "calibrated": self.calibrated,
            "trunk_sha256": self.trunk_sha256,
            "notes": list(self.notes),
        }

    def summary(self) -> str:
        iv = f" [{self.interval.low:.4f}, {self.interval.high:.4f}]" if self.interval else ""
        lines = [
            f"LPIPS diversity {self.mean:.4f}{iv} over {self.n_meshes} meshes x {self.samples} samples "
            f"x {self.views} views ({self.protocol.get('name', '?')}, checksum {self.protocol.get('checksum', '?')})"
        ]
        return "\n".join(lines + self.notes)


def mesh_diversity(model: LPIPSModel, renders: torch.Tensor) -> float:
    """One mesh's diversity: mean LPIPS over sample pairs and views.

    Args:
        renders: (S, V, 3, H, W) uint8, S >= 2 textures rendered with the same V views.
    """
    if renders.dim() != 5 or renders.dtype != torch.uint8:
        raise InputDataError(f"expected (S, V, 3, H, W) uint8 renders, got {tuple(renders.shape)} {renders.dtype}")
    s, v = renders.shape[:2]
    if s < 2:
        raise InputDataError(f"LPIPS diversity needs at least 2 samples per mesh, got {s}")
    iu = np.triu_indices(s, 1)
    return float(np.mean([model.pairwise(renders[:, k])[iu].mean() for k in range(v)]))
