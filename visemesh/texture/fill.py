"""Filling a texture's unknown texels from its known ones: pull-push interpolation
(Gortler et al. 1996) and, per part of the face, each mouth part's fill colour.

Gortler, S. J., Grzeszczuk, R., Szeliski, R., Cohen, M. F. (1996). The Lumigraph. SIGGRAPH.
"""

from __future__ import annotations

import numpy as np

from visemesh.formats import Image
from visemesh.registration.generic_face import CAVITY, SKIN
from visemesh.texture.atlas import AtlasRaster

MIN_PART_SEEN = 0.01  # a mouth part seen clear of edges on fewer than this share of its
# texels takes its colour from its samples near edges too


def pull_push(image: Image, known: np.ndarray) -> Image:
    """Fill unknown pixels from known ones by pull-push (Gortler et al. 1996).

    image : (h, w, c) float32; known : (h, w) bool. Known pixels are returned unchanged.
    """
    h, w, c = image.shape
    if known.all() or not known.any():
        return image.copy()
    side = 1 << int(np.ceil(np.log2(max(h, w, 2))))
    # Premultiplied colour (zero where unknown) and weight, capped at 1 per cell.
    colour = np.zeros((side, side, c), np.float32)
    weight = np.zeros((side, side), np.float32)
    colour[:h, :w] = image
    colour[:h, :w][~known] = 0
    weight[:h, :w] = known
    levels = [(colour, weight)]
    while levels[-1][1].shape[0] > 1:  # pull: 2x2 sums, as four strided adds
        col, wt = levels[-1]
        csum = col[0::2, 0::2] + col[1::2, 0::2] + col[0::2, 1::2] + col[1::2, 1::2]
        wsum = wt[0::2, 0::2] + wt[1::2, 0::2] + wt[0::2, 1::2] + wt[1::2, 1::2]
        # Normalise to weight min(wsum, 1): a cell with any data counts as fully known.
        csum *= (np.minimum(wsum, 1) / np.maximum(wsum, 1e-12))[..., None]
        levels.append((csum, np.minimum(wsum, 1)))
    filled = levels[-1][0] / np.maximum(levels[-1][1], 1e-12)[..., None]
    for col, wt in reversed(levels[1:-1]):  # push: fill the holes from the coarser level
        up = np.repeat(np.repeat(filled, 2, axis=0), 2, axis=1)
        filled = col + up * (1 - wt[..., None])
    # Finest level: only the unknown pixels take a value, straight from the parent cell.
    out = np.array(image, np.float32)
    ry, rx = np.nonzero(~known)
    out[ry, rx] = filled[ry // 2, rx // 2]
    return out


def part_fill(samples: np.ndarray, code: int) -> np.ndarray:
    """The colour (3,) that a mouth part's unseen texels take from its samples (k, 3), linear.

    Their median; for the cavity, the median of the darker half (by luma). The cavity is the
    mouth's unlit back, and a cavity seen only beside the teeth, tongue and lips takes their
    colours in most of its samples: the median of all of them made the demo's SS cavity the
    teeth's white and nn's the lips' red.
    """
    if code == CAVITY and len(samples) >= 2:
        luma = samples @ np.array([0.2126, 0.7152, 0.0722])
        samples = samples[np.argsort(luma, kind="stable")[: len(samples) // 2]]
    return np.median(samples, axis=0)


def inpaint_by_part(
    texture: Image,
    known: np.ndarray,
    raster: AtlasRaster,
    codes: np.ndarray,
    weak: np.ndarray | None = None,
) -> tuple[Image, np.ndarray]:
    """Fill each part's unknown texels from that part's known texels alone.

    The atlas packs charts of different parts side by side, so one pull-push over the whole
    texture paints unseen teeth with skin or eye colours. Skin is filled by pull-push (it
    continues smoothly); the mouth's parts take the median colour of their known texels: their
    known texels border the lips, and pull-push spread the lips' colour over the unseen back of
    the cavity, which is dark. Parts with no known texel are left to the final, global pass.
    codes (p,) is each rasterised texel's part (`texel_parts`). weak (size, size) bool, or None:
    texels seen only near an edge, whose samples are still in `texture`; they count for a mouth
    part's median when fewer than MIN_PART_SEEN of its texels are known. Returns the texture
    and the updated known mask (size, size).
    """
    size = texture.shape[0]
    out = texture.copy()
    flat_known = known.reshape(-1)
    done = flat_known.copy()
    flat_weak = np.zeros_like(flat_known) if weak is None else weak.reshape(-1)
    for code in np.unique(codes):
        texels = raster.texel[codes == code]
        have = flat_known[texels]
        todo = texels[~have]
        if code != SKIN and have.sum() < MIN_PART_SEEN * len(texels):
            # Seen (almost) only near edges (the upper teeth between lip and cavity): the
            # median of those samples, which bears a share of the neighbours' colours.
            have = have | flat_weak[texels]
        if len(todo) == 0 or not have.any():
            continue
        if code == SKIN:
            mine = np.zeros(size * size, bool)
            mine[texels[have]] = True
            filled = pull_push(texture, mine.reshape(size, size)).reshape(-1, 3)
            out.reshape(-1, 3)[todo] = filled[todo]
        else:
            out.reshape(-1, 3)[todo] = part_fill(texture.reshape(-1, 3)[texels[have]], code)
        done[todo] = True
    return out, done.reshape(size, size)
