"""A vectorised triangle rasteriser: every pixel centre inside every triangle, with barycentrics
and optional perspective-correct depth. Used to bake textures, build depth buffers and
rasterise the UV atlas.
"""

from __future__ import annotations

import numpy as np

from visemesh.parallel import thread_map

CHUNK = 1 << 20  # candidate pixels per rasterisation chunk: bounds memory


def rasterise(
    xy: np.ndarray, width: int, height: int, depth: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Every pixel centre inside every triangle, vectorised.

    xy    : (m, 3, 2) float triangle corners in pixels, pixel centres at integers.
    depth : optional (m, 3) positive depths; returned per pixel, interpolated as 1/z.
    Returns (pix, tri, bary, z): pix (p,) int64 flat index y * width + x, tri (p,) int32,
    bary (p, 3) float32 (weights of corners 0, 1, 2), z (p,) float32 or None. A pixel on an
    edge shared by two triangles appears once for each; degenerate triangles are skipped.
    """
    xy = np.asarray(xy, np.float64)
    lo = np.ceil(xy.min(axis=1) - 1e-9)
    hi = np.floor(xy.max(axis=1) + 1e-9)
    x0 = np.clip(lo[:, 0], 0, width - 1).astype(np.int64)
    y0 = np.clip(lo[:, 1], 0, height - 1).astype(np.int64)
    nx = np.where(hi[:, 0] < 0, 0, np.maximum(np.minimum(hi[:, 0], width - 1) - x0 + 1, 0))
    ny = np.where(hi[:, 1] < 0, 0, np.maximum(np.minimum(hi[:, 1], height - 1) - y0 + 1, 0))
    nx, ny = nx.astype(np.int64), ny.astype(np.int64)
    # Barycentrics as affine functions of the offset (dx, dy) from the box's first pixel:
    # bary_i = a_i dx + b_i dy + c_i. Offsets are small integers, so float32 is exact enough.
    (ax, ay), (bx, by), (cx, cy) = xy[:, 0].T, xy[:, 1].T, xy[:, 2].T
    area = (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)
    ok = (np.abs(area) > 1e-12) & (nx > 0) & (ny > 0)
    inv = np.where(ok, 1.0 / np.where(ok, area, 1.0), 0.0)
    ox, oy = x0 - ax, y0 - ay
    a1, b1 = (cy - ay) * inv, -(cx - ax) * inv
    a2, b2 = -(by - ay) * inv, (bx - ax) * inv
    coef = np.c_[a1, b1, a1 * ox + b1 * oy, a2, b2, a2 * ox + b2 * oy].astype(np.float32)
    counts = np.where(ok, nx * ny, 0)
    tris = np.flatnonzero(counts)
    # Chunks of whole triangles so that no chunk holds much more than CHUNK candidates;
    # independent, so they run on the cores side by side.
    ends = np.cumsum(counts[tris])
    cuts = (
        np.unique(np.r_[np.searchsorted(ends, np.arange(CHUNK, ends[-1], CHUNK)) + 1, len(tris)])
        if len(tris)
        else np.zeros(0, np.int64)
    )
    spans = list(zip(np.r_[0, cuts[:-1]].tolist(), cuts.tolist()))
    dep = None if depth is None else np.asarray(depth, np.float32)

    def one(span: tuple[int, int]) -> tuple:
        sel = tris[span[0] : span[1]]
        c = counts[sel]
        tri = np.repeat(sel, c)
        k = np.arange(len(tri), dtype=np.int64) - np.repeat(np.cumsum(c) - c, c)
        dy, dx = np.divmod(k, nx[tri])
        fx, fy = dx.astype(np.float32), dy.astype(np.float32)
        cf = coef[tri]
        w1 = cf[:, 0] * fx + cf[:, 1] * fy + cf[:, 2]
        w2 = cf[:, 3] * fx + cf[:, 4] * fy + cf[:, 5]
        w0 = 1 - w1 - w2
        inside = np.flatnonzero((w0 >= -1e-6) & (w1 >= -1e-6) & (w2 >= -1e-6))
        tri = tri[inside]
        bary = np.empty((len(inside), 3), np.float32)
        bary[:, 0], bary[:, 1], bary[:, 2] = w0[inside], w1[inside], w2[inside]
        np.clip(bary, 0, 1, out=bary)
        pix = (y0[tri] + dy[inside]) * width + x0[tri] + dx[inside]
        z = None if dep is None else 1 / (bary / dep[tri]).sum(axis=1)
        return pix, tri.astype(np.int32), bary, z

    parts = thread_map(one, spans)
    if not parts:
        empty = np.zeros(0, np.int64)
        return (
            empty,
            empty.astype(np.int32),
            np.zeros((0, 3), np.float32),
            None if depth is None else np.zeros(0, np.float32),
        )
    return (
        np.concatenate([q[0] for q in parts]),
        np.concatenate([q[1] for q in parts]),
        np.concatenate([q[2] for q in parts]),
        None if depth is None else np.concatenate([q[3] for q in parts]),
    )
