"""Extraction: Inception features of protocol renders of real (GT) and generated textures.

    real_features      GT-textured test meshes -> `FeatureSet` (cached once per dataset + protocol)
    fake_features      generated textures {(shape id, k): (3, R, R)} -> `FeatureSet`
    evaluate_textures  both in one pass (real and generated renders share G-buffers) -> `EvalResult`
    lpips_diversity    S textures per mesh -> `eval.lpips_diversity.LPIPSResult`

Real and generated textures pass through the protocol's texture rules first
(`eval.renders.real_texture` / `fake_texture`); cache keys hash the textures as rendered.
Cameras come from the protocol and (shape id, view index[, sample index]), never from
iteration order, so features do not depend on batch size, listing order or which other shapes
are evaluated. Per-render features are cached by content (`eval.cache`).
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch
from tqdm import tqdm

from eval.bootstrap import bootstrap_mean
from eval.cache import EvalCache
from eval.feature_sets import EvalResult, FeatureSet, compute_metrics
from eval.features import InceptionFeatures, file_sha1, resolve_inception_weights
from eval.lpips_diversity import LPIPSResult, build_lpips, mesh_diversity
from eval.metrics import fid_statistics
from eval.protocol import Protocol, get_protocol
from eval.renders import EvalInputError, ViewLookup, check_texture, fake_texture, real_texture, render_views
from eval.resize import quantize
from pointuv.data.shape import PreparedShape
from pointuv.io import sha1_array
from pointuv.render.gbuffer import mesh_hash


@dataclass
class _Job:
    role: str
    sample: int
    texture: torch.Tensor


class Extractor:
    """Inception loaded on first use (a fully cached evaluation never loads it)."""

    def __init__(self, protocol: Protocol, weights_path, batch_size: int):
        self.protocol, self.batch_size = protocol, batch_size
        self.weights_path = resolve_inception_weights(weights_path, protocol.weights_sha1)
        self.sha1 = file_sha1(self.weights_path)
        self._net: InceptionFeatures | None = None

    def __call__(self, images_uint8: torch.Tensor) -> np.ndarray:
        if self._net is None:
            self._net = InceptionFeatures(self.protocol, self.weights_path, batch_size=self.batch_size)
        return self._net(images_uint8).numpy()


def _shape_features(
    shape: PreparedShape, jobs: Sequence[_Job], protocol: Protocol, cache: EvalCache, extract: Extractor
) -> list[np.ndarray]:
    """(V, D) features of each job on one mesh; views looked up once per camera set, on a miss."""
    m_sha = mesh_hash(shape.vertices, shape.faces, shape.uv)
    lookups: dict[str, ViewLookup] = {}
    out = []
    for job in jobs:
        cams = protocol.cameras(shape.shape_id, job.role, job.sample)
        key = cache.feature_key(protocol, extract.sha1, m_sha, sha1_array(job.texture.numpy()), cams)
        feats = cache.load_features(key)
        if feats is None or feats.shape != (protocol.views, protocol.feature_dim):
            stream = protocol.camera_stream(job.role, job.sample)
            if stream not in lookups:
                lookups[stream] = ViewLookup.of_shape(shape, cams, protocol, cache.gbuffer_dir)
            feats = extract(lookups[stream].render_uint8(job.texture, protocol.background))
            cache.save_features(key, feats)
        out.append(np.asarray(feats, np.float32))
    return out


def _feature_set(shape_ids: list[str], jobs: list[_Job], feats: list[np.ndarray]) -> FeatureSet:
    v = feats[0].shape[0]
    return FeatureSet(
        features=np.concatenate(feats),
        groups=np.repeat(np.asarray(shape_ids, dtype=str), v),
        views=np.tile(np.arange(v), len(feats)),
        samples=np.repeat(np.asarray([j.sample for j in jobs], np.int64), v),
    )


def _real_entries(shapes: Sequence[PreparedShape], protocol: Protocol) -> list[tuple[str, str, str]]:
    # keyed by the texture the real render uses (the protocol's rule), so the GT and its
    # dilated twin never share a cache entry
    return [
        (s.shape_id, mesh_hash(s.vertices, s.faces, s.uv), sha1_array(real_texture(s, protocol).numpy()))
        for s in shapes
    ]


def _check_unique(shapes: Sequence[PreparedShape], at_least: int = 1) -> None:
    ids = [s.shape_id for s in shapes]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise EvalInputError(f"shape ids listed more than once: {', '.join(dup)}")
    if len(ids) < at_least:
        raise EvalInputError(
            f"{'evaluation' if at_least > 1 else 'feature extraction'} needs at least "
            f"{at_least} mesh{'es' if at_least > 1 else ''}, got {len(ids)}"
        )


def real_features(
    shapes: Sequence[PreparedShape],
    protocol: Protocol | None = None,
    *,
    cache_dir: str | Path | None = None,
    progress: bool = True,
    weights_path: str | Path | None = None,
    batch_size: int = 16,
) -> FeatureSet:
    """Features of the GT-textured meshes' protocol renders (the real set).

    Cached as a whole per (protocol features checksum, weights, shape ids + mesh + GT texture
    hashes), with its mean and covariance; and per mesh, so a new subset reuses renders.
    """
    protocol = protocol or get_protocol()
    _check_unique(shapes)
    cache, extract = EvalCache(cache_dir), Extractor(protocol, weights_path, batch_size)
    return _real_set(shapes, protocol, cache, extract, progress, {})


def _real_set(shapes, protocol, cache, extract, progress, computed: dict[str, np.ndarray]) -> FeatureSet:
    key = cache.real_set_key(protocol, extract.sha1, _real_entries(shapes, protocol))
    hit = cache.load_real(key)
    if hit is not None:
        return FeatureSet(hit["features"], hit["groups"], hit["views"], np.zeros(len(hit["views"]), np.int64))
    feats, jobs = [], []
    for s in tqdm(shapes, desc="real renders", disable=not progress):
        job = _Job("real", 0, real_texture(s, protocol))
        feats.append(
            computed[s.shape_id] if s.shape_id in computed else _shape_features(s, [job], protocol, cache, extract)[0]
        )
        jobs.append(job)
    fs = _feature_set([s.shape_id for s in shapes], jobs, feats)
    st = fid_statistics(fs.features)
    cache.save_real(key, fs.features, fs.groups, fs.views, st.mu, st.sigma)
    return fs


def _grouped_textures(shapes: Sequence[PreparedShape], textures: Mapping[tuple[str, int], torch.Tensor]):
    by_id = {s.shape_id: s for s in shapes}
    unknown = sorted({sid for sid, _ in textures} - set(by_id))
    if unknown:
        raise EvalInputError(
            f"textures given for shape ids that are not being evaluated: {', '.join(unknown[:10])}"
            + (" ..." if len(unknown) > 10 else "")
        )
    grouped: dict[str, list[int]] = defaultdict(list)
    for sid, k in textures:
        grouped[sid].append(int(k))
    missing = sorted(set(by_id) - set(grouped))
    if missing:
        raise EvalInputError(
            f"no generated texture for shape id(s) {', '.join(missing[:10])}"
            + (" ..." if len(missing) > 10 else "")
            + "; every evaluated shape needs at least one"
        )
    return {sid: sorted(ks) for sid, ks in grouped.items()}


def fake_features(
    shapes: Sequence[PreparedShape],
    textures: Mapping[tuple[str, int], torch.Tensor],
    protocol: Protocol | None = None,
    *,
    cache_dir: str | Path | None = None,
    progress: bool = True,
    weights_path: str | Path | None = None,
    batch_size: int = 16,
) -> FeatureSet:
    """Features of generated textures' protocol renders.

    Args:
        textures: (shape id, sample index) -> (3, R, R) float in [0, 1] in that shape's atlas.
    """
    protocol = protocol or get_protocol()
    _check_unique(shapes)
    cache, extract = EvalCache(cache_dir), Extractor(protocol, weights_path, batch_size)
    return _evaluate_pass(shapes, textures, protocol, cache, extract, progress, with_real=False)[1]


def _evaluate_pass(shapes, textures, protocol, cache, extract, progress, with_real: bool):
    grouped = _grouped_textures(shapes, textures)
    real_cached = with_real and cache.has_real(
        cache.real_set_key(protocol, extract.sha1, _real_entries(shapes, protocol))
    )
    real_feats: dict[str, np.ndarray] = {}
    ids, jobs, feats = [], [], []
    for s in tqdm(shapes, desc="renders + features", disable=not progress):
        js = [
            _Job(
                "fake",
                k,
                fake_texture(
                    s, check_texture(s, textures[(s.shape_id, k)], f"shape {s.shape_id!r} sample {k}"), protocol
                ),
            )
            for k in grouped[s.shape_id]
        ]
        todo = js + ([_Job("real", 0, real_texture(s, protocol))] if with_real and not real_cached else [])
        out = _shape_features(s, todo, protocol, cache, extract)
        if len(todo) > len(js):
            real_feats[s.shape_id] = out[-1]
        ids += [s.shape_id] * len(js)
        jobs += js
        feats += out[: len(js)]
    fake = _feature_set(ids, jobs, feats)
    real = _real_set(shapes, protocol, cache, extract, False, real_feats) if with_real else None
    return real, fake


def evaluate_textures(
    shapes: Sequence[PreparedShape],
    textures: Mapping[tuple[str, int], torch.Tensor],
    protocol: Protocol | None = None,
    *,
    cache_dir: str | Path | None = None,
    progress: bool = True,
    bootstrap: int = 0,
    bootstrap_seed: int = 0,
    weights_path: str | Path | None = None,
    batch_size: int = 16,
) -> EvalResult:
    """FID / KID of generated textures against the GT textures of the same meshes.

    Args:
        shapes: the evaluated (test) meshes, each with its GT texture; ids must be unique.
        textures: (shape id, sample index) -> (3, R, R) float tensor in [0, 1], R = the shape's
            atlas resolution; every shape needs at least one sample, and no others may appear.
            Values outside [0, 1] are clipped when the render is quantised, as writing a PNG would.
        protocol: default pointuv-v1.
        cache_dir: feature / G-buffer cache (None = nothing kept).
        progress: show tqdm bars.
        bootstrap, bootstrap_seed: resamples over meshes for intervals (0 = none).
        weights_path: Inception weights file (default: see `eval.features`).
        batch_size: Inception batch (results do not depend on it).

    Raises:
        EvalInputError: texture shape / dtype / NaN, unknown or missing shape ids (naming them).
        eval.features.WeightsError: weights missing or with the wrong checksum.
    """
    protocol = protocol or get_protocol()
    _check_unique(shapes, at_least=2)
    cache, extract = EvalCache(cache_dir), Extractor(protocol, weights_path, batch_size)
    real, fake = _evaluate_pass(shapes, textures, protocol, cache, extract, progress, with_real=True)
    return compute_metrics(
        real, fake, protocol, weights_sha1=extract.sha1, bootstrap=bootstrap, bootstrap_seed=bootstrap_seed
    )


def lpips_diversity(
    shapes: Sequence[PreparedShape],
    textures_per_shape: Mapping[str, torch.Tensor | Sequence[torch.Tensor]],
    protocol: Protocol | None = None,
    *,
    trunk: str | None = None,
    weights_path: str | Path | None = None,
    cache_dir: str | Path | None = None,
    bootstrap: int = 0,
    bootstrap_seed: int = 0,
    progress: bool = True,
):
    """LPIPS diversity: per mesh, mean pairwise LPIPS of its S textures over the same views.

    Args:
        textures_per_shape: shape id -> (S, 3, R, R) float in [0, 1] (or a list of (3, R, R)),
            S >= 2 (the paper uses protocol.lpips_samples = 5); every shape must have an entry.
        protocol: its `lpips_trunk` is the LPIPS network (default: pointuv-v1, the paper's
            AlexNet-LPIPS, or pointuv-v1 with `lpips_trunk=trunk` when `trunk` is given).
        trunk: the LPIPS network, "alexnet" (the paper's; needs torchvision's file), "st-alex"
            (calibrated, not the paper's; needs the stlpips-pytorch wheel's file) or "random"
            (uncalibrated); the result's notes say which when it is not the paper's. With a
            protocol it may only repeat the protocol's `lpips_trunk`.
        weights_path: that network's weights file (`eval.lpips_weights.network_weights_path`).

    Returns:
        `eval.lpips_diversity.LPIPSResult`. All samples of a mesh use the cameras of sample 0.
    """
    if protocol is None:
        protocol = get_protocol(lpips_trunk=trunk or "alexnet")
    elif trunk is not None and trunk != protocol.lpips_trunk:
        raise EvalInputError(
            f"LPIPS network {trunk!r} is not the protocol's ({protocol.label} measures with "
            f"lpips_trunk={protocol.lpips_trunk!r}); pass the protocol with lpips_trunk={trunk!r}"
        )
    model = build_lpips(protocol.lpips_trunk, weights_path)
    per_mesh: dict[str, float] = {}
    counts = set()
    for s in tqdm(shapes, desc="LPIPS diversity", disable=not progress):
        if s.shape_id not in textures_per_shape:
            raise EvalInputError(f"no textures for shape id {s.shape_id!r} in the LPIPS diversity input")
        tex = textures_per_shape[s.shape_id]
        tex = torch.stack(list(tex)) if not isinstance(tex, torch.Tensor) else tex
        if len(tex) < 2:
            raise EvalInputError(f"shape {s.shape_id!r}: LPIPS diversity needs at least 2 textures, got {len(tex)}")
        counts.add(len(tex))
        tex = torch.stack(
            [
                fake_texture(s, check_texture(s, t, f"shape {s.shape_id!r} LPIPS texture {i}"), protocol)
                for i, t in enumerate(tex)
            ]
        )
        renders = render_views(s, tex, protocol, role="fake", samples=[0] * len(tex), cache_dir=cache_dir)
        per_mesh[s.shape_id] = mesh_diversity(model, quantize(renders))
    values = np.array([per_mesh[s.shape_id] for s in shapes])
    notes = [model.note] if model.note else []
    if counts != {protocol.lpips_samples}:
        notes.append(
            f"textures per mesh {sorted(counts)} differ from the protocol's lpips_samples={protocol.lpips_samples}"
        )
    return LPIPSResult(
        mean=float(values.mean()) if len(values) else math.nan,
        per_mesh=per_mesh,
        samples=max(counts) if counts else 0,
        views=protocol.views,
        trunk=model.trunk,
        calibrated=model.calibrated,
        trunk_sha256=model.trunk_sha256,
        interval=bootstrap_mean(values, bootstrap, bootstrap_seed),
        protocol=protocol.to_json(),
        notes=notes,
    )
