"""LPIPS diversity (paper Fig. 8 and Table 3): how different a method's textures of one mesh are.

For each mesh, S generated textures (paper: 5) are rendered with the same protocol views; the
mesh's score is the mean LPIPS over all S(S-1)/2 pairs and all views; the reported number is the
mean over meshes (per-mesh values are kept). Renders are compared as the 8-bit images the
protocol produces, at full resolution, background included (it is the same in every sample).

LPIPS is the `lpips` package (v0.1 linear heads, AlexNet trunk). The wheel ships only the linear
heads; the AlexNet trunk is torchvision's `alexnet-owt-7be5be79.pth`, looked up (never
downloaded) at: an explicit path (`eval.lpips_weights`), $POINTUV_LPIPS_TRUNK, then
`$TORCH_HOME/hub/checkpoints/`. Without it, `trunk="alexnet"` is an error; `trunk="random"` uses
a seeded random trunk, and every output made with it says "LPIPS uncalibrated (random trunk)".
The network is built with a random trunk (which never triggers a download) and the trunk
weights, when used, are loaded from the file with `weights_only=True`.
"""

from __future__ import annotations

import hashlib
import os
import warnings
from dataclasses import dataclass, field
from itertools import combinations
from pathlib import Path

import lpips
import numpy as np
import torch

from eval.bootstrap import Interval
from eval.schema import LPIPS_RANDOM_NOTE
from pointuv.errors import InputDataError, PointUVError, SettingError

ALEXNET_FILE = "alexnet-owt-7be5be79.pth"
ALEXNET_SHA256_PREFIX = "7be5be79"  # torchvision names its files by sha256 prefix
TRUNK_ENV = "POINTUV_LPIPS_TRUNK"
TRUNKS = ("alexnet", "random")


class LPIPSWeightsError(PointUVError, ValueError):
    """The AlexNet trunk file is missing or is not torchvision's file."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def alexnet_trunk_path(path: str | Path | None = None) -> Path:
    """The checked AlexNet trunk weights file.

    Raises:
        LPIPSWeightsError: missing (naming where it was looked for and the alternatives), or a
            file whose sha256 does not start with torchvision's 7be5be79.
    """
    if path:
        candidate, where = Path(path), "eval.lpips_weights"
    elif os.environ.get(TRUNK_ENV):
        candidate, where = Path(os.environ[TRUNK_ENV]), f"${TRUNK_ENV}"
    else:
        candidate, where = Path(torch.hub.get_dir()) / "checkpoints" / ALEXNET_FILE, "torchvision's hub cache"
    if not candidate.is_file():
        raise LPIPSWeightsError(
            f"LPIPS AlexNet trunk not found at {candidate} ({where}); copy torchvision's {ALEXNET_FILE} "
            f"(AlexNet_Weights.IMAGENET1K_V1) there or point {TRUNK_ENV} / eval.lpips_weights at it, "
            "or choose the random trunk for an uncalibrated diversity score "
            "(command line: --set eval.lpips_trunk=random; "
            'Python: trunk="random")'
        )
    digest = _sha256(candidate)
    if not digest.startswith(ALEXNET_SHA256_PREFIX):
        raise LPIPSWeightsError(
            f"{candidate}: sha256 {digest[:16]}... is not torchvision's {ALEXNET_FILE} "
            f"(sha256 prefix {ALEXNET_SHA256_PREFIX})"
        )
    return candidate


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
    """An `lpips.LPIPS` network and what its trunk is.

    Attributes:
        net: the lpips module (eval mode, CPU).
        trunk: "alexnet" (calibrated) or "random".
        trunk_sha256: of the trunk file, None for the random trunk.
    """

    net: torch.nn.Module
    trunk: str
    trunk_sha256: str | None = None

    @property
    def calibrated(self) -> bool:
        return self.trunk == "alexnet"

    @property
    def note(self) -> str | None:
        return None if self.calibrated else LPIPS_RANDOM_NOTE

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
    """LPIPS v0.1 with an AlexNet trunk, offline.

    Args:
        trunk: "alexnet" (torchvision ImageNet weights, required to exist) or "random"
            (seeded random trunk; uncalibrated).
        weights_path: explicit trunk file (see `alexnet_trunk_path`).
        seed: seeds the random trunk.

    Raises:
        LPIPSWeightsError: "alexnet" and the trunk file is missing or wrong.
    """
    if trunk not in TRUNKS:
        raise SettingError(f"lpips trunk must be one of {TRUNKS}, got {trunk!r}")
    path = alexnet_trunk_path(weights_path) if trunk == "alexnet" else None
    with torch.random.fork_rng(devices=[]), warnings.catch_warnings():
        torch.manual_seed(seed)
        warnings.simplefilter("ignore", UserWarning)  # torchvision's `pretrained=` deprecation notice
        net = lpips.LPIPS(net="alex", version="0.1", pnet_rand=True, verbose=False)
    sha = None
    if path is not None:
        load_trunk(net.net, torch.load(path, map_location="cpu", weights_only=True))
        sha = _sha256(path)
    return LPIPSModel(net=net.eval(), trunk=trunk, trunk_sha256=sha)


@dataclass
class LPIPSResult:
    """Mean pairwise LPIPS diversity over meshes.

    Attributes:
        mean: mean over meshes of each mesh's mean pairwise LPIPS.
        per_mesh: shape id -> that mesh's mean over pairs and views.
        samples, views: textures per mesh, views per texture.
        trunk, calibrated, trunk_sha256: the LPIPS trunk used.
        interval: bootstrap over meshes of the mean (None without bootstrap).
        protocol: {"name", "checksum", "spec"} of the protocol the renders follow.
        notes: e.g. "LPIPS uncalibrated (random trunk)".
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
        raise ValueError(f"expected (S, V, 3, H, W) uint8 renders, got {tuple(renders.shape)} {renders.dtype}")
    s, v = renders.shape[:2]
    if s < 2:
        raise InputDataError(f"LPIPS diversity needs at least 2 samples per mesh, got {s}")
    iu = np.triu_indices(s, 1)
    return float(np.mean([model.pairwise(renders[:, k])[iu].mean() for k in range(v)]))
