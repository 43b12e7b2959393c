"""Seed derivation: every random stream is named by integers, never by iteration order.

`derive_seed(a, b, ...)` hashes a tuple of non-negative integers into a 63-bit seed (numpy's
SeedSequence, which is designed so that nearby tuples give unrelated streams). Training seeds
per-sample generators from (train.seed, step, index in the global batch); sampling seeds a
texture from (seed, shape id, sample index). Every tag that names a stream (integer domain
tags, a texture's sub-streams, the string tags of text-keyed streams) is defined here, so two
purposes can never share a stream by accident.
"""

from __future__ import annotations

import hashlib

import numpy as np

from pointuv.errors import SettingError

# Domain tags keep the streams of different purposes apart.
INIT = 1  # network initialisation
BATCH_ORDER = 2  # which shapes each step trains on
SAMPLE = 3  # per-sample training randomness (timesteps, noise, condition dropout, views)
DROPOUT = 4  # the global torch RNG inside a step (nn.Dropout) per rank
TEXTURE = 5  # sampling: one texture per (shape id, sample index)

# Sub-streams of one texture's seed (derive_seed(seed, tag)), so the stages of a cascade draw
# independent noise from the same texture seed.
COARSE_NOISE = 0  # Point-UV: the coarse stage's point-colour noise
FINE_NOISE = 1  # Point-UV: the fine stage's UV noise
STYLE_DRAW = 2  # Point-UV: the uniform style label of a texture (pointuv.methods.pointuv)
COARSE_STYLE_DRAW = 0x57F1E  # the coarse stage's own style draw when called without labels (pointuv.stages.coarse)

# String tags of streams keyed by text (hashed together with the run seed and a shape id).
RENDER_BANK = "render-bank"  # the rendering loss's fixed views per shape (`render_bank_seed`)
# Camera streams of the evaluation protocol (eval.protocol.Protocol.camera_stream): one shared
# stream when cameras are paired, else one for the real render and one per generated sample.
CAMERA_SHARED = "shared"
CAMERA_REAL = "real"
CAMERA_FAKE = "fake"  # written "fake:<sample index>"


def derive_seed(*parts: int) -> int:
    """A 63-bit seed from non-negative integers; equal tuples give equal seeds on every platform."""
    ints = [int(p) for p in parts]
    if any(p < 0 for p in ints):
        raise SettingError(f"derive_seed: parts must be non-negative integers, got {ints}")
    hi, lo = np.random.SeedSequence(ints).generate_state(2, np.uint32)
    return ((int(hi) << 32) | int(lo)) & ((1 << 63) - 1)


def string_key(text: str) -> int:
    """A stable 63-bit integer for a string (e.g. a shape id), independent of PYTHONHASHSEED."""
    return int.from_bytes(hashlib.sha1(text.encode()).digest()[:8], "big") & ((1 << 63) - 1)


def texture_seed(seed: int, shape_id: str, sample_index: int) -> int:
    """Seed of generated texture `sample_index` of shape `shape_id` under run seed `seed`."""
    return derive_seed(TEXTURE, seed, string_key(shape_id), sample_index)


def render_bank_seed(shape_id: str, seed: int) -> int:
    """Seed of a shape's view bank in the rendering loss (pointuv.stages.render_loss): from
    (seed, shape id) only: sha1("render-bank:<seed>:<shape id>")[:8] little-endian, >> 1."""
    return int.from_bytes(hashlib.sha1(f"{RENDER_BANK}:{seed}:{shape_id}".encode()).digest()[:8], "little") >> 1


def view_seed(protocol: str, camera_seed: int, stream: str, shape_id: str, view: int) -> int:
    """64-bit seed of one protocol view (eval.protocol.Protocol.cameras):
    sha256("<protocol>|<camera_seed>|<stream>|<shape id>|<view>")[:8] little-endian."""
    key = f"{protocol}|{camera_seed}|{stream}|{shape_id}|{int(view)}".encode()
    return int.from_bytes(hashlib.sha256(key).digest()[:8], "little")
