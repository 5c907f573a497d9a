"""The per-frame blend of the viseme meshes and textures: which visemes a frame uses and their
weighted sums (docs/method.md step 5).

A frame's vertices are sum_v w_v * fitted_v and its texture sum_v w_v * texture_v, texel by
texel, in linear light (``blend_space = "encoded"`` blends the sRGB-encoded values instead, the
paper's plain RGB blend). `blend_textures` is the CPU reference of the shader's blend
(`visemesh.rendering.scene`).
"""

from __future__ import annotations

import numpy as np

from pipeline import InputError
from visemesh.formats import Image, Points
from visemesh.texture.images import srgb_decode, srgb_encode

MAX_ACTIVE = 16  # textures one frame may blend (sampler units in the shader)
WEIGHT_EPS = 1e-6  # weights below this are treated as 0 (timeline rounding)
BLEND_SPACES = ("linear", "encoded")


def active_visemes(
    weights: np.ndarray, max_active: int = MAX_ACTIVE
) -> tuple[np.ndarray, np.ndarray]:
    """The visemes a frame blends: indices (ascending) and their weights, renormalised to 1.

    weights : (n_visemes,) non-negative, summing to 1.  Weights below `WEIGHT_EPS` are dropped;
    beyond ``max_active`` only the largest are kept (ties: lower index first).
    Returns (k,) int32 indices and (k,) float32 weights.
    """
    w = np.asarray(weights, dtype=np.float64)
    idx = np.flatnonzero(w > WEIGHT_EPS)
    if len(idx) > max_active:
        order = np.lexsort((idx, -w[idx]))  # by weight descending, then index
        idx = np.sort(idx[order[:max_active]])
    if len(idx) == 0:
        raise InputError("a frame has no positive weight; timeline rows must sum to 1")
    kept = w[idx] / w[idx].sum()
    return idx.astype(np.int32), kept.astype(np.float32)


def blend_vertices(vertices: np.ndarray, indices: np.ndarray, weights: np.ndarray) -> Points:
    """sum_k weights[k] * vertices[indices[k]].

    vertices : (n_visemes, n, 3) float32, metres.  indices, weights : (k,) from `active_visemes`.
    Returns (n, 3) float32.  Accumulates in float64 so the result does not depend on k's order.
    """
    out = np.zeros(vertices.shape[1:], dtype=np.float64)
    for i, w in zip(indices.tolist(), weights.tolist()):
        out += w * vertices[i]
    return out.astype(np.float32)


def blend_textures(
    textures: np.ndarray, indices: np.ndarray, weights: np.ndarray, blend_space: str = "linear"
) -> Image:
    """The CPU reference of the shader's texture blend (tests, notebooks).

    textures : (n_visemes, h, w, 3) float32, linear.  Returns (h, w, 3) float32 linear.
    ``blend_space = "encoded"`` blends sRGB-encoded values, then decodes (the paper's blend).
    """
    if blend_space not in BLEND_SPACES:
        raise InputError(f"blend_space {blend_space!r} is unknown; use one of {BLEND_SPACES}")
    out = np.zeros(textures.shape[1:], dtype=np.float64)
    for i, w in zip(indices.tolist(), weights.tolist()):
        out += w * (srgb_encode(textures[i]) if blend_space == "encoded" else textures[i])
    return (srgb_decode(out) if blend_space == "encoded" else out).astype(np.float32)
