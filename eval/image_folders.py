"""Image folders: FID / KID between two folders of images (clean-fid's folder mode).

Every image of a folder (not recursive) is read as 8-bit RGB, alpha composited onto white;
each image is its own bootstrap group.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from eval.cache import EvalCache
from eval.extraction import Extractor
from eval.feature_sets import FeatureSet
from eval.protocol import Protocol, get_protocol
from eval.renders import EvalInputError
from pointuv.io import ImageReadError, load_rgb, sha1_array

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".webp")
LOSSY_EXTENSIONS = (".jpg", ".jpeg", ".webp")


def load_image_folder(folder: str | Path) -> tuple[list[str], np.ndarray, list[str]]:
    """Every image in a folder (not recursive), sorted by name, as one uint8 array.

    Returns:
        (names, images (N, H, W, 3) uint8, notices). Alpha is composited onto white (noticed).

    Raises:
        EvalInputError: missing folder, fewer than 2 images, a non-RGB image (grayscale, CMYK,
            16-bit, ...), or an image whose size differs from the first one (naming the file).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise EvalInputError(f"{folder}: not a folder of images")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
    if len(files) < 2:
        raise EvalInputError(
            f"{folder}: {len(files)} image(s) with extension {'/'.join(IMAGE_EXTENSIONS)}; "
            "FID / KID need at least 2 per side"
        )
    names, images, notices, alpha = [], [], [], []
    for p in files:
        # the one image reader first: a missing, non-image, truncated or oversized file is an
        # error naming it; only then is the (now known good) header asked for its mode
        try:
            img, had_alpha = load_rgb(p)
        except ImageReadError as e:  # the reader's message names the file and the problem
            raise EvalInputError(str(e)) from None
        with Image.open(p) as im:
            mode = im.mode
        if mode not in ("RGB", "RGBA", "P"):
            raise EvalInputError(
                f"{p}: image mode {mode} is not RGB (grayscale, CMYK and 16-bit images are not "
                "protocol renders); convert it to 8-bit RGB"
            )
        if images and img.shape != images[0].shape:
            raise EvalInputError(
                f"{p}: size {img.shape[1]}x{img.shape[0]} differs from {files[0].name} "
                f"({images[0].shape[1]}x{images[0].shape[0]}); a folder must hold one image size"
            )
        if had_alpha:
            alpha.append(p.name)
        names.append(p.name)
        images.append(img)
    if alpha:
        notices.append(
            f"{folder}: {len(alpha)} image(s) with alpha composited onto white: "
            + ", ".join(alpha[:5])
            + (" ..." if len(alpha) > 5 else "")
        )
    lossy = [n for n in names if Path(n).suffix.lower() in LOSSY_EXTENSIONS]
    if lossy:
        notices.append(
            f"{folder}: {len(lossy)} image(s) in a lossy format (the protocol renders PNG): "
            + ", ".join(lossy[:5])
            + (" ..." if len(lossy) > 5 else "")
        )
    return names, np.stack(images), notices


def folder_features(
    folder: str | Path,
    protocol: Protocol | None = None,
    *,
    cache_dir: str | Path | None = None,
    progress: bool = True,
    weights_path: str | Path | None = None,
    batch_size: int = 16,
) -> tuple[FeatureSet, list[str]]:
    """Features of a folder of images, and loading notices.

    Each image is its own group, named by its path, so two folders never share groups and the
    bootstrap resamples them independently (folder images are not paired).
    """
    protocol = protocol or get_protocol()
    names, images, notices = load_image_folder(folder)
    cache, extract = EvalCache(cache_dir), Extractor(protocol, weights_path, batch_size)
    feats = []
    for i in tqdm(range(0, len(images), batch_size), desc=f"features {Path(folder).name}", disable=not progress):
        chunk = images[i : i + batch_size]
        keys = [cache.image_key(protocol, extract.sha1, sha1_array(im)) for im in chunk]
        got = [cache.load_features(k) for k in keys]
        miss = [j for j, g in enumerate(got) if g is None]
        if miss:
            new = extract(torch.from_numpy(chunk[miss]).permute(0, 3, 1, 2))
            for j, f in zip(miss, new):
                got[j] = f[None]
                cache.save_features(keys[j], f[None])
        feats += [np.asarray(g, np.float32).reshape(1, -1) for g in got]
    n = len(names)
    groups = np.asarray([str(Path(folder).resolve() / name) for name in names], dtype=str)
    return FeatureSet(np.concatenate(feats), groups, np.zeros(n, np.int64), np.zeros(n, np.int64)), notices
