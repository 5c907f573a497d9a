"""A small z-buffer triangle rasteriser in numpy, shared by the emulated scanner and the camera.

The virtual studio has to see its subject twice: the range finder samples the surface visible
from the scanner, the camera paints it into a photo. Both need, per pixel, which triangle is in
front and where on it the pixel lands. Triangles of the synthetic head are about a pixel in size,
so every triangle is expanded into the pixel centres inside its bounding box at once (no Python
loop over triangles) and a sort keeps the nearest candidate per pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Triangles covering more pixels than this are dropped: the studio's meshes are fine enough
# that only a degenerate projection (a vertex at the eye) makes one that large.
MAX_PIXELS_PER_TRIANGLE = 4096


@dataclass(frozen=True)
class Raster:
    """What is seen at each pixel.

    face : (h, w) int32, the triangle in front, -1 where nothing is.
    bary : (h, w, 3) float64, perspective-correct barycentric weights of that triangle's
           vertices (interpolate any per-vertex attribute with them); 0 where face is -1.
    """

    face: np.ndarray
    bary: np.ndarray

    def interpolate(self, faces: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Per-vertex ``values`` (n, k) interpolated at every covered pixel: (h, w, k)."""
        covered = self.face >= 0
        out = np.zeros(self.face.shape + (values.shape[1],), dtype=np.float64)
        tri = faces[self.face[covered]]
        w = self.bary[covered]
        out[covered] = np.einsum("pj,pjk->pk", w, values[tri])
        return out


def rasterise(
    pixels: np.ndarray, depth: np.ndarray, faces: np.ndarray, width: int, height: int
) -> Raster:
    """Rasterise projected triangles, nearest first; samples at integer pixel centres.

    pixels : (n, 2) float64, vertex positions in pixels (x = column, y = row; (0, 0) is the
             centre of the top-left pixel).
    depth  : (n,) float64, distance along the viewing axis, metres; vertices with depth <= 0
             are behind the viewer and their triangles are skipped.
    faces  : (m, 3) int vertex indices.
    """
    faces = np.asarray(faces, dtype=np.int64)
    p = pixels[faces]  # (m, 3, 2)
    z = depth[faces]  # (m, 3)
    lo = np.ceil(p.min(axis=1)).astype(np.int64)
    hi = np.floor(p.max(axis=1)).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi[:, 0] = np.minimum(hi[:, 0], width - 1)
    hi[:, 1] = np.minimum(hi[:, 1], height - 1)
    span = hi - lo + 1
    count = np.where((span > 0).all(axis=1) & (z > 0).all(axis=1), span[:, 0] * span[:, 1], 0)
    count[count > MAX_PIXELS_PER_TRIANGLE] = 0
    tri = np.repeat(np.arange(len(faces)), count)
    face = np.full((height, width), -1, np.int32)
    bary = np.zeros((height, width, 3))
    if len(tri) == 0:
        return Raster(face, bary)
    # Offset of each candidate inside its triangle's box, without a loop.
    start = np.cumsum(count) - count
    local = np.arange(len(tri)) - np.repeat(start, count)
    sx = span[tri, 0]
    px = lo[tri, 0] + local % sx
    py = lo[tri, 1] + local // sx
    a, b, c = p[tri, 0], p[tri, 1], p[tri, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    ok = np.abs(area) > 1e-12
    safe = np.where(ok, area, 1.0)
    w0 = ((b[:, 0] - px) * (c[:, 1] - py) - (b[:, 1] - py) * (c[:, 0] - px)) / safe
    w1 = ((c[:, 0] - px) * (a[:, 1] - py) - (c[:, 1] - py) * (a[:, 0] - px)) / safe
    w2 = 1.0 - w0 - w1
    eps = -1e-9
    inside = ok & (w0 >= eps) & (w1 >= eps) & (w2 >= eps)
    tri, px, py = tri[inside], px[inside], py[inside]
    ws = np.stack([w0[inside], w1[inside], w2[inside]], axis=1)
    # Perspective correction: screen-space weights over depth, renormalised, are the weights
    # of the 3D point where the pixel's ray meets the triangle's plane.
    wz = ws / z[tri]
    wz /= wz.sum(axis=1, keepdims=True)
    pixel_depth = 1.0 / (ws / z[tri]).sum(axis=1)
    key = py * width + px
    order = np.lexsort((tri, pixel_depth, key))  # ties broken by triangle id: deterministic
    key_sorted = key[order]
    first = order[np.r_[True, key_sorted[1:] != key_sorted[:-1]]]
    face.reshape(-1)[key[first]] = tri[first]
    bary.reshape(-1, 3)[key[first]] = wz[first]
    return Raster(face, bary)
