"""Python API of the evaluation: textures in, FID / KID / LPIPS out, under a named protocol.

Stages, with tensors between them (each usable on its own), and the module that owns each:
    render_views       textures (B, 3, R, R) -> protocol renders (B, V, 3, H, W)     `eval.renders`
    ViewLookup         one mesh's views -> 8-bit protocol images of any texture     `eval.renders`
    real_features      GT-textured test meshes -> `FeatureSet`                       `eval.extraction`
    fake_features      generated textures -> `FeatureSet`                            `eval.extraction`
    evaluate_textures  both in one pass (real and generated renders share G-buffers) `eval.extraction`
    lpips_diversity    S textures per mesh -> `LPIPSResult`                          `eval.extraction`
    compute_metrics    two `FeatureSet`s -> `EvalResult` (FID, KID, intervals, N)    `eval.feature_sets`
    folder_features    a folder of images -> `FeatureSet` (clean-fid's folder mode)  `eval.image_folders`
    load_texture_folder  a sample folder -> {(shape id, k): texture}             `pointuv.data.samples`

Generated textures are keyed by (shape id, sample index); cameras come from the protocol and
(shape id, view index[, sample index]), never from iteration order, so numbers do not depend on
batch size, listing order or which other shapes are evaluated. Renders are quantised to 8 bits
exactly as PNG files would be before any feature is computed.
"""
from __future__ import annotations

from eval.extraction import evaluate_textures, fake_features, lpips_diversity, real_features
from eval.feature_sets import MIN_FID_IMAGES, EvalResult, FeatureSet, compute_metrics
from eval.image_folders import IMAGE_EXTENSIONS, LOSSY_EXTENSIONS, folder_features, load_image_folder
from eval.lpips_diversity import LPIPSResult
from eval.renders import EvalInputError, ViewLookup, render_views
from pointuv.data.samples import SampleFolderError, load_texture_folder

__all__ = [
    "IMAGE_EXTENSIONS", "LOSSY_EXTENSIONS", "MIN_FID_IMAGES", "EvalInputError", "EvalResult", "FeatureSet",
    "LPIPSResult", "SampleFolderError", "ViewLookup", "compute_metrics", "evaluate_textures", "fake_features",
    "folder_features", "load_image_folder", "load_texture_folder", "lpips_diversity", "real_features", "render_views",
]
