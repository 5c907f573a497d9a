"""The mouth as a viewer sees it: what lies in front, and what shows through the opening.

View coordinates along an axis, orthographic or from a pinhole (`view_coords`); the front-most
triangle over a point (`front_hit`, `skin_front_depth`); the opening's polygon
(`opening_polygon`); the scan points seen through it (`mouth_points` from the scanner,
`mouth_interior_points` along the head's axis for the skin's fit); vertices pushed behind the
skin (`behind_skin`, `in_front_of_skin`).
"""

from __future__ import annotations

import numpy as np

from visemesh.formats import Points
from visemesh.rendering.plots import inside_polygon

# What the scanner saw through the opening (`mouth_points`), metres.

LIP_MARGIN_M = 0.0008  # scan points this close to the inner-lip loop (in 2D) are lip, not mouth
BEHIND_LIPS_M = 0.0015  # mouth points lie at least this far behind the nearby lip loop


def view_coords(
    points: Points,
    axis: np.ndarray,
    up: np.ndarray,
    centre: np.ndarray | None = None,
    scale_m: float = 1.0,
) -> np.ndarray:
    """Image-plane coordinates (n, 2) of points seen along -`axis`.

    centre None: orthographic (metres across the axis). Given (3,), a pinhole there: the
    direction from `centre`, scaled so that one unit is one metre at distance `scale_m`, which
    is how the scanner saw a point through the mouth opening (its rays are not parallel to the
    head's axis: the back of the mouth is seen several millimetres lower than the lips).
    """
    side = np.cross(up, axis)
    to2 = np.stack([side, up], axis=1)
    if centre is None:
        return points @ to2
    rel = points - centre
    dist = np.maximum(-(rel @ axis), 1e-6)
    return (rel @ to2) * (scale_m / dist)[:, None]


def front_hit(
    vertices: Points,
    faces: np.ndarray,
    query: Points,
    axis: np.ndarray,
    up: np.ndarray,
    centre: np.ndarray | None = None,
    scale_m: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """The front-most triangle of `faces` over each query point, seen along `axis`.

    vertices : (n, 3) metres; faces : (m, 3) int; query : (q, 3) metres (only their position
    across the view matters); axis, up : (3,) unit vectors (view direction toward the viewer,
    image up); centre, scale_m : a pinhole viewer (see `view_coords`), None orthographic.
    Returns (depth (q,) height along `axis` of the hit, -inf where no triangle covers the
    point; face (q,) int64 index into `faces`, -1 where none).
    """
    from scipy.spatial import cKDTree

    depth = np.full(len(query), -np.inf)
    hit = np.full(len(query), -1, np.int64)
    if len(faces) == 0 or len(query) == 0:
        return depth, hit
    tri = vertices[faces]
    t2 = view_coords(tri.reshape(-1, 3), axis, up, centre, scale_m).reshape(-1, 3, 2)
    qd = view_coords(query, axis, up, centre, scale_m)
    cent = t2.mean(1)
    radius = np.linalg.norm(t2 - cent[:, None], axis=2).max()
    tree = cKDTree(cent)
    for qi, cand in enumerate(tree.query_ball_point(qd, radius * 1.01)):
        if not cand:
            continue
        c = np.asarray(cand)
        a, b, cc = t2[c, 0], t2[c, 1], t2[c, 2]
        v0, v1, v2 = b - a, cc - a, qd[qi] - a
        den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
        ok = np.abs(den) > 1e-18
        den = np.where(ok, den, 1.0)
        l1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
        l2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
        inside = ok & (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1)
        if inside.any():
            z = tri[c] @ axis
            zq = np.where(
                inside, z[:, 0] + l1 * (z[:, 1] - z[:, 0]) + l2 * (z[:, 2] - z[:, 0]), -np.inf
            )
            k = int(np.argmax(zq))
            depth[qi], hit[qi] = zq[k], c[k]
    return depth, hit


def skin_front_depth(
    skin_v: Points, skin_f: np.ndarray, query: Points, axis: np.ndarray, up: np.ndarray
) -> np.ndarray:
    """Height along `axis` of the front-most skin triangle covering each query point when
    seen along `axis` (-inf where no triangle covers it: the mouth opening)."""
    return front_hit(skin_v, skin_f, query, axis, up)[0]


def opening_polygon(loop2: np.ndarray) -> np.ndarray:
    """The mouth opening as a polygon (h, 2): the convex hull of the inner-lip loop in the
    image plane. The opening of a viseme is close to convex, and the hull does not lose the
    opening where a fit leaves a few lower-lip vertices stuck to the upper lip."""
    from scipy.spatial import ConvexHull

    try:
        return loop2[ConvexHull(loop2).vertices]
    except Exception:  # degenerate (a closed mouth: the loop is a line)
        return loop2


def mouth_points(
    scan: Points,
    loop_xyz: Points,
    axis: np.ndarray,
    up: np.ndarray,
    centre: np.ndarray | None = None,
    scale_m: float = 1.0,
) -> np.ndarray:
    """Which scan points the scanner saw through the mouth opening, (N,) bool.

    scan : (N, 3) metres; loop_xyz : (k, 3) the fitted inner-lip loop, in order; centre,
    scale_m : the scanner as a pinhole (`view_coords`). A point is in the mouth when, seen from
    the scanner, it lies inside the loop more than LIP_MARGIN_M from it, and it is more than
    BEHIND_LIPS_M behind the nearest loop vertices (not the lips' own inner surface).
    """
    from scipy.spatial import cKDTree

    poly = opening_polygon(view_coords(loop_xyz, axis, up, centre, scale_m))
    q = view_coords(scan, axis, up, centre, scale_m)
    inside = inside_polygon(poly, q)
    if not inside.any():
        return inside
    # Distance from each candidate to the loop's edges, in the image plane.
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    qi = q[inside]
    t = np.clip(
        ((qi[:, None] - a[None]) * ab[None]).sum(2) / np.maximum((ab**2).sum(1), 1e-18), 0, 1
    )
    dist = np.linalg.norm(qi[:, None] - (a[None] + t[..., None] * ab[None]), axis=2).min(1)
    loop2 = view_coords(loop_xyz, axis, up, centre, scale_m)
    _, near = cKDTree(loop2).query(qi, k=min(4, len(loop2)))
    lip_depth = (loop_xyz @ axis)[np.atleast_2d(near)].min(1)
    ok = (dist > LIP_MARGIN_M) & (scan[inside] @ axis < lip_depth - BEHIND_LIPS_M)
    out = np.zeros(len(scan), bool)
    out[np.flatnonzero(inside)[ok]] = True
    return out


def behind_skin(
    vertices: Points,
    ids: np.ndarray,
    skin_f: np.ndarray,
    axis: np.ndarray,
    up: np.ndarray,
    clearance_m: float,
) -> tuple[Points, int]:
    """Move each of the vertices `ids` that stands in front of the skin (faces `skin_f`), seen
    along `axis` (unit (3,); `up` the view's up), back along it until it lies clearance_m
    behind the skin over it; vertices no skin covers (in the mouth's opening) stay. Returns
    (vertices, how many moved)."""
    out = np.array(vertices, np.float64, copy=True)
    if len(ids) == 0:
        return out, 0
    excess = np.maximum(in_front_of_skin(out, ids, skin_f, axis, up, clearance_m)[1], 0.0)
    out[ids] -= excess[:, None] * axis
    return out, int(np.sum(excess > 0))


def in_front_of_skin(
    vertices: Points,
    ids: np.ndarray,
    skin_f: np.ndarray,
    axis: np.ndarray,
    up: np.ndarray,
    clearance_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(front, excess), (k,) each, for the vertices `ids`: the skin's front over each seen
    along `axis` (-inf where none covers it), and how far the vertex stands in front of the
    place clearance_m behind it (0 where no skin covers it)."""
    front = skin_front_depth(vertices, skin_f, vertices[ids], axis, up)
    excess = np.where(np.isfinite(front), (vertices[ids] @ axis) - (front - clearance_m), 0.0)
    return front, excess


def mouth_interior_points(
    scan: Points, loop_xyz: Points, forward: np.ndarray, up: np.ndarray, margin_m: float = 0.0015
) -> np.ndarray:
    """(N,) bool: scan points the scanner saw through the mouth opening.

    scan (N, 3) and loop_xyz (k, 3) the fitted inner-lip loop in order, metres; forward, up (3,)
    the head's axes. These are the person's teeth, tongue and mouth cavity, which the skin does
    not model. A point is in the mouth when, seen along the head's axis, it lies inside the loop
    and either more than `margin_m` from it (the fitted loop is known to about a millimetre, and
    no skin lies in the opening) or also behind the lips (`mouth_points`, the test
    that places the interior on these points, so skin and interior split the scan one way).
    The depth test alone misses teeth that stand level with the lips' inner edge.
    """
    scan = np.asarray(scan, np.float64)
    loop_xyz = np.asarray(loop_xyz, np.float64)
    forward, up = np.asarray(forward, np.float64), np.asarray(up, np.float64)
    to2 = np.stack([np.cross(up, forward), up], axis=1)
    poly, q = loop_xyz @ to2, scan @ to2
    inside = inside_polygon(poly, q)
    out = mouth_points(scan, loop_xyz, forward, up)
    if inside.any():
        a, ab = poly, np.roll(poly, -1, axis=0) - poly
        qi = q[inside]
        t = np.clip(
            ((qi[:, None] - a[None]) * ab[None]).sum(2) / np.maximum((ab**2).sum(1), 1e-18), 0, 1
        )
        dist = np.linalg.norm(qi[:, None] - (a[None] + t[..., None] * ab[None]), axis=2).min(1)
        out[np.flatnonzero(inside)[dist > margin_m]] = True
    return out
