"""The UV atlas in texture space: which texels of a square texture lie in which atlas
triangle, with their barycentric coordinates, and which part (skin, teeth, ...) each
triangle and texel belongs to.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from visemesh.formats import Faces
from visemesh.geometry.raster import rasterise
from visemesh.registration.generic_face import CAVITY, SKIN


@dataclass(frozen=True)
class AtlasRaster:
    """Which texels of a size x size texture lie in which atlas triangle, and where in it."""

    size: int
    texel: np.ndarray  # (p,) int64 flat index row * size + col, unique, sorted
    tri: np.ndarray  # (p,) int32 triangle (face) index
    bary: np.ndarray  # (p, 3) float32 barycentric weights of the triangle's corners


_RASTER_CACHE: OrderedDict = OrderedDict()


_RASTER_LOCK = threading.Lock()


def rasterise_atlas(uv: np.ndarray, faces_uv: Faces, size: int) -> AtlasRaster:
    """Rasterise the atlas in texture space; cached in memory per (atlas bytes, size), so the
    visemes of one run share it.

    uv : (k, 2) float32 in [0, 1], v up.  faces_uv : (m, 3) int32.  size : texels per side.
    Texel (row r, col c) has its centre at u = (c + 0.5) / size, v = 1 - (r + 0.5) / size.
    """
    key = (
        hashlib.sha256(
            np.ascontiguousarray(uv, np.float32).tobytes()
            + np.ascontiguousarray(faces_uv, np.int32).tobytes()
        ).hexdigest(),
        size,
    )
    with _RASTER_LOCK:
        if key in _RASTER_CACHE:
            _RASTER_CACHE.move_to_end(key)
            return _RASTER_CACHE[key]
    uv = np.asarray(uv, np.float64)
    pix = np.c_[uv[:, 0] * size - 0.5, (1.0 - uv[:, 1]) * size - 0.5]
    texel, tri, bary, _ = rasterise(pix[np.asarray(faces_uv)], size, size)
    # A texel on an edge shared by two triangles comes from both; keep one (the same point).
    # A scatter keeps the last writer per texel, which is all we need, without sorting.
    owner = np.full(size * size, -1, np.int64)
    owner[texel] = np.arange(len(texel))
    keep = owner[owner >= 0]
    raster = AtlasRaster(size, texel[keep], tri[keep], bary[keep])
    with _RASTER_LOCK:
        _RASTER_CACHE[key] = raster
        while len(_RASTER_CACHE) > 4:
            _RASTER_CACHE.popitem(last=False)
    return raster


def face_parts(faces: Faces, part: np.ndarray) -> np.ndarray:
    """The part code (skin, teeth, ...) of each face, (m,): the highest code of its corners,
    except the cavity's first ring of faces, which shares its rim vertices with the inner
    lips: the lips' inner side, skin (lip-red, from the photo or the lips beside it). Baked
    as cavity, that ring showed as a dark band under the upper lip and dark wedges at the
    mouth's corners from a camera lower than the scanner that fitted the rim."""
    codes = np.asarray(part)[np.asarray(faces)]
    out = codes.max(axis=1)
    rim = (codes.min(axis=1) == SKIN) & (out == CAVITY)
    out[rim] = SKIN
    return out


def texel_parts(raster: AtlasRaster, faces: Faces, part: np.ndarray) -> np.ndarray:
    """The part code of each rasterised texel, (p,): its face's (`face_parts`)."""
    return face_parts(faces, part)[raster.tri]
