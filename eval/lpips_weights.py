"""Where the LPIPS networks' weights files are, and which network a config's choice means.

Every LPIPS network but the random one loads a weights file that is looked up, never
downloaded, and checked by sha256 before use (docs/protocol.md, "LPIPS"):

    "alexnet"  torchvision's ImageNet AlexNet, `alexnet-owt-7be5be79.pth`: an explicit path
               (`eval.lpips_weights`), $POINTUV_LPIPS_TRUNK, then `$TORCH_HOME/hub/checkpoints/`;
               its sha256 must start with torchvision's 7be5be79.
    "st-alex"  the `stlpips-pytorch` 0.0.2 wheel's `weights/vST0.0/alex_shift_tolerant.pth`: an
               explicit path, $POINTUV_ST_LPIPS_WEIGHTS, then the installed wheel's data files
               (found without importing the wheel's code); its full sha256 is pinned.

`resolve_trunk` turns a config's "auto" into "alexnet" when the paper's file is found, else
"st-alex". This module reads files only; `eval.lpips_diversity` builds the networks.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
from pathlib import Path

import torch

from pointuv.errors import PointUVError, SettingError

LPIPS_TRUNKS = ("alexnet", "st-alex", "random")  # the LPIPS networks (`eval.lpips_diversity`)
CHOICES = (*LPIPS_TRUNKS, "auto")  # what `eval.lpips_trunk` may say

ALEXNET_FILE = "alexnet-owt-7be5be79.pth"
ALEXNET_SHA256_PREFIX = "7be5be79"  # torchvision names its files by sha256 prefix
TRUNK_ENV = "POINTUV_LPIPS_TRUNK"
ST_ALEX_WHEEL = "stlpips-pytorch==0.0.2"
ST_ALEX_PACKAGE = "stlpips_pytorch"
ST_ALEX_FILE = "weights/vST0.0/alex_shift_tolerant.pth"  # inside the installed package
ST_ALEX_SHA256 = "b356b382f96010f77d085ee8343ecd9fd322d0a56e8de2b2d0549fafcad8b9ee"  # of the 0.0.2 wheel's file
ST_ALEX_ENV = "POINTUV_ST_LPIPS_WEIGHTS"


class LPIPSWeightsError(PointUVError, ValueError):
    """An LPIPS weights file that is missing or is not the pinned file."""


@functools.lru_cache(maxsize=8)
def _sha256_cached(path: str, size: int, mtime_ns: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sha256_of(path: Path) -> str:
    """sha256 of a file, hashed once per (path, size, mtime) in a process: the 233 MB AlexNet
    file is probed by every protocol that resolves "auto"."""
    st = Path(path).stat()
    return _sha256_cached(str(Path(path).resolve()), st.st_size, st.st_mtime_ns)


def _alexnet_candidate(path: str | Path | None) -> tuple[Path, str]:
    if path:
        return Path(path), "eval.lpips_weights"
    if os.environ.get(TRUNK_ENV):
        return Path(os.environ[TRUNK_ENV]), f"${TRUNK_ENV}"
    return Path(torch.hub.get_dir()) / "checkpoints" / ALEXNET_FILE, "torchvision's hub cache"


def alexnet_trunk_path(path: str | Path | None = None) -> Path:
    """The checked AlexNet trunk weights file of the paper's LPIPS.

    Raises:
        LPIPSWeightsError: missing (naming where it was looked for and the alternatives), or a
            file whose sha256 does not start with torchvision's 7be5be79.
    """
    candidate, where = _alexnet_candidate(path)
    if not candidate.is_file():
        raise LPIPSWeightsError(
            f"LPIPS AlexNet trunk not found at {candidate} ({where}); copy torchvision's {ALEXNET_FILE} "
            f"(AlexNet_Weights.IMAGENET1K_V1) there or point {TRUNK_ENV} / eval.lpips_weights at it, "
            "or choose the random trunk for an uncalibrated diversity score "
            "(command line: --set eval.lpips_trunk=random; "
            'Python: trunk="random"), or the calibrated shift-tolerant LPIPS, which is not the '
            f"paper's metric (--set eval.lpips_trunk=st-alex, from the {ST_ALEX_WHEEL} wheel)"
        )
    digest = sha256_of(candidate)
    if not digest.startswith(ALEXNET_SHA256_PREFIX):
        raise LPIPSWeightsError(
            f"{candidate}: sha256 {digest[:16]}... is not torchvision's {ALEXNET_FILE} "
            f"(sha256 prefix {ALEXNET_SHA256_PREFIX})"
        )
    return candidate


def _st_alex_candidate(path: str | Path | None) -> tuple[Path | None, str]:
    if path:
        return Path(path), "eval.lpips_weights"
    if os.environ.get(ST_ALEX_ENV):
        return Path(os.environ[ST_ALEX_ENV]), f"${ST_ALEX_ENV}"
    spec = importlib.util.find_spec(ST_ALEX_PACKAGE)  # locates the package without running it
    if spec is None or not spec.submodule_search_locations:
        return None, f"the {ST_ALEX_WHEEL} wheel, which is not installed"
    return Path(next(iter(spec.submodule_search_locations))) / ST_ALEX_FILE, f"the installed {ST_ALEX_PACKAGE}"


def st_alex_weights_path(path: str | Path | None = None) -> Path:
    """The checked ST-LPIPS AlexNet weights file (`stlpips-pytorch` 0.0.2's `alex_shift_tolerant.pth`).

    Raises:
        LPIPSWeightsError: missing (naming where it was looked for and how to provide it), or a
            file whose sha256 is not the pinned wheel's.
    """
    candidate, where = _st_alex_candidate(path)
    if candidate is None or not candidate.is_file():
        at = f"at {candidate} ({where})" if candidate is not None else f"({where})"
        raise LPIPSWeightsError(
            f"ST-LPIPS AlexNet weights not found {at}; install the pinned wheel "
            f"(pip install {ST_ALEX_WHEEL}, as constraints.txt pins it) or point {ST_ALEX_ENV} / "
            f"eval.lpips_weights at its {ST_ALEX_PACKAGE}/{ST_ALEX_FILE}, or choose the random trunk for "
            "an uncalibrated diversity score (--set eval.lpips_trunk=random)"
        )
    digest = sha256_of(candidate)
    if digest != ST_ALEX_SHA256:
        raise LPIPSWeightsError(
            f"{candidate}: sha256 {digest[:16]}... is not {ST_ALEX_WHEEL}'s {ST_ALEX_FILE} "
            f"(sha256 {ST_ALEX_SHA256[:16]}...)"
        )
    return candidate


def network_weights_path(trunk: str, path: str | Path | None = None) -> Path | None:
    """The checked weights file of LPIPS network `trunk` (None for "random"); `path` is
    `eval.lpips_weights` ("" or None: the network's own lookup order).

    Raises:
        LPIPSWeightsError: see `alexnet_trunk_path` and `st_alex_weights_path`.
    """
    if trunk not in LPIPS_TRUNKS:
        raise SettingError(f"lpips trunk must be one of {LPIPS_TRUNKS}, got {trunk!r}")
    if trunk == "alexnet":
        return alexnet_trunk_path(path or None)
    if trunk == "st-alex":
        return st_alex_weights_path(path or None)
    return None


def resolve_trunk(choice: str, path: str | Path | None = None) -> str:
    """The LPIPS network a config's `eval.lpips_trunk` names: "alexnet", "st-alex" and "random"
    as they are; "auto" is "alexnet" when the paper's AlexNet file is found, else "st-alex".

    Under "auto" an explicit `path` (`eval.lpips_weights`) is told apart by its sha256:
    torchvision's AlexNet file -> "alexnet", the pinned ST-LPIPS file -> "st-alex". Without one,
    the AlexNet lookup ($POINTUV_LPIPS_TRUNK, torchvision's cache) decides; whether the ST-LPIPS
    file exists is checked where LPIPS is measured (`network_weights_path`).

    Raises:
        ValueError: an unknown choice.
        LPIPSWeightsError: under "auto", an explicit file that is neither network's, or an
            AlexNet file found where it was looked for whose checksum is wrong.
    """
    if choice not in CHOICES:
        raise SettingError(f"lpips trunk must be one of {CHOICES}, got {choice!r}")
    if choice != "auto":
        return choice
    if path:
        p = Path(path)
        if not p.is_file():
            raise LPIPSWeightsError(f"{p} (eval.lpips_weights): no such file")
        digest = sha256_of(p)
        if digest.startswith(ALEXNET_SHA256_PREFIX):
            return "alexnet"
        if digest == ST_ALEX_SHA256:
            return "st-alex"
        raise LPIPSWeightsError(
            f"{p} (eval.lpips_weights): sha256 {digest[:16]}... is neither torchvision's {ALEXNET_FILE} "
            f"nor {ST_ALEX_WHEEL}'s {ST_ALEX_FILE}"
        )
    candidate, _ = _alexnet_candidate(None)
    if not candidate.is_file():
        return "st-alex"
    alexnet_trunk_path(None)  # present: it must be the right file
    return "alexnet"
