"""The mouth interior's colours pooled over the visemes whose mouths are open, and put back on a
texture: the upper teeth on an open viseme's (stages teeth and texture: why, in their
docstrings), the whole interior on the texture a glTF viewer shows at every weight (stage
export: a viewer draws one texture, the neutral's, whose closed mouth never showed its teeth).
"""

from __future__ import annotations

import numpy as np

from visemesh.texture.fill import pull_push

OPEN_MIN_M = 0.002  # inner lips further apart than this: the mouth is open


def mouth_opening_m(vertices: np.ndarray, landmarks: np.ndarray) -> float:
    """Distance between the fitted inner lips' midpoints (iBUG 62 and 66), metres.

    vertices : (n, 3) metres; landmarks : (68,) vertex indices."""
    lm = np.asarray(landmarks)
    v = np.asarray(vertices, np.float64)
    return float(np.linalg.norm(v[lm[62]] - v[lm[66]]))


def pool_texels(textures: list[np.ndarray], texels: np.ndarray) -> np.ndarray:
    """(k, 3) float32: the per-channel median of each of `texels` (k,) (flat atlas indices)
    over `textures` ((size, size, 3) linear each; at least one)."""
    flat = np.stack([np.asarray(t, np.float32).reshape(-1, 3)[texels] for t in textures])
    return np.median(flat, axis=0).astype(np.float32)


def with_pooled_teeth(
    texture: np.ndarray, teeth: np.ndarray, known: np.ndarray, in_atlas: np.ndarray
) -> tuple[np.ndarray, int]:
    """`texture` (size, size, 3) with the texels `known` ((size, size) bool: the upper teeth's)
    taken from `teeth`; the texels outside the atlas's charts (`in_atlas` (size, size) bool:
    False) filled again from the charts (pull-push), so that sampling across a chart's border
    finds the new colours. Returns (texture, texels taken)."""
    take = np.flatnonzero(np.asarray(known, bool))
    if len(take) == 0:
        return np.asarray(texture, np.float32), 0
    size = texture.shape[0]
    out = np.asarray(texture, np.float32).reshape(-1, 3).copy()
    out[take] = np.asarray(teeth, np.float32).reshape(-1, 3)[take]
    return pull_push(out.reshape(size, size, 3), np.asarray(in_atlas, bool)), int(len(take))


def with_pooled_interior(
    neutral: np.ndarray,
    opened: list[np.ndarray],
    interior: np.ndarray,
    in_atlas: np.ndarray,
    seen: list[np.ndarray] | None = None,
) -> tuple[np.ndarray, int]:
    """`neutral` (size, size, 3) linear with the `interior` texels ((size, size) bool: the
    teeth's, the tongue's, the cavity's) each the median of `opened` (the open visemes'
    textures) over those whose photo saw it (`seen`: one (size, size) bool each, None: all),
    or over all of them where none did; unchanged where no viseme is open. Returns (texture,
    texels taken)."""
    texels = np.flatnonzero(np.asarray(interior, bool))
    if not opened or not len(texels):
        return np.asarray(neutral, np.float32), 0
    pooled = np.zeros((neutral.shape[0] * neutral.shape[1], 3), np.float32)
    pooled[texels] = pool_texels(opened, texels)
    if seen is not None:
        samples = np.stack([np.asarray(t, np.float32).reshape(-1, 3)[texels] for t in opened])
        saw = np.stack([np.asarray(m, bool).reshape(-1)[texels] for m in seen])
        masked = np.where(saw[..., None], samples, np.nan)
        some = saw.any(axis=0)
        pooled[texels[some]] = np.nanmedian(masked[:, some], axis=0)
    return with_pooled_teeth(neutral, pooled.reshape(neutral.shape), interior, in_atlas)
