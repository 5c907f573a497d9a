"""Landmark and lip constraints of the non-rigid fit.

Given landmarks spread over a patch (`landmark_patches`), their independent errors reduced
(`lip_landmark_prior`), an open mouth's midline inner lip set to the lip's edge on the scan
(`lip_edge_height`), landmarks moved onto the scan's surface (`onto_scan`); the inner-lip
loop's two arcs (`loop_sides`) and the lips' inner edges where the scanner saw them
(`lip_edges_in_view`).
"""

from __future__ import annotations

import numpy as np

from visemesh.formats import Points
from visemesh.registration.params import Params
from visemesh.registration.regions import INNER_LIP, LIP_LANDMARKS, LIP_MIRROR, OUTER_LIP

COLUMN_HALF_WIDTH_M = 0.0015  # `lip_edges_in_view`: its image columns at least this wide
GAP_M = 0.002  # ... an empty stretch this long in one ends the lip
BEYOND_M = 0.001  # ... and so does one this long seen past it
EDGE_REACH_M = 0.0025  # an open lip's edge found further from a given 62 or 66 is not its own


def landmark_patches(
    template: Points,
    start: Points,
    ids: np.ndarray,
    targets: Points,
    weights: np.ndarray,
    rows: list[int],
    share: float,
    sigma_m: float,
    among: np.ndarray | None = None,
) -> tuple[np.ndarray, Points, np.ndarray]:
    """Landmark terms `rows` of (ids (k,), targets (k, 3), weights (k,)) spread over the
    vertices about their own: `share` of each one's weight goes to the vertices `among` (n,)
    bool (None: all) within 2.5 sigma_m of it on the template (Gaussian weights), each to the
    landmark's target offset by where it lies from the landmark's vertex in `start`, so that
    they move as one piece. Returns the terms with the patches' rows appended.

    The fit spreads the jaw line's landmarks (iBUG 0-16, on the template's outline) over the
    outline about them: alone each pulled one vertex of the membrane's free edge, a cusp (up
    to 9.5 mm out of line on the demo, spikes along the chin in every frame). Spread over the
    skin as well, the demo's fidelity rose 0.6 dB but ICT's whole-mesh error 0.79 -> 1.08 mm
    (each landmark's 1.5 mm noise carried over a patch the scan saw).
    """
    eligible = np.ones(len(template), bool) if among is None else np.asarray(among, bool)
    add_ids, add_pos, add_w = [ids], [targets], [np.asarray(weights, np.float64).copy()]
    for r in rows:
        centre = ids[r]
        d = np.linalg.norm(template - template[centre], axis=1)
        near = np.flatnonzero((d < 2.5 * sigma_m) & (d > 0) & eligible)
        if not len(near):
            continue
        w = np.exp(-0.5 * (d[near] / sigma_m) ** 2)
        add_ids.append(near)
        add_pos.append(targets[r] + start[near] - start[centre])
        add_w.append(add_w[0][r] * share * w / w.sum())
        add_w[0][r] *= 1.0 - share
    return np.concatenate(add_ids), np.concatenate(add_pos), np.concatenate(add_w)


def lip_landmark_prior(
    given: Points, reference: Points, lateral: np.ndarray, params: Params
) -> Points:
    """The 20 given lip landmarks (iBUG 48-67, (20, 3)) with their independent errors reduced.

    Across the surface only the landmarks say where the lips' contours lie, and the landmark
    term follows them: on ICT, with 1.5 mm perturbations, the fitted lip landmarks kept all of
    theirs. Three priors on each landmark's displacement from `reference` (the same landmarks on
    the fit's start, so the priors bear on how the lips moved, not on their shape):
    * along each contour it is near its two neighbours' mean (lip_contour_smoothing; not the
      corners, where the contour turns);
    * it mirrors its left-right partner's about the head's midsagittal plane, `lateral` (3,)
      unit being that plane's normal (lip_symmetry; a midline point's sideways part shrinks);
    * each outer mouth corner moves with its inner one (lip_corner_pairing).
    Each moves the displacement its share of the way to the prior's prediction, less so the
    further that is: by 1 / (1 + (gap / lip_prior_tolerance_mm)^2), so a real departure (the
    demo's wide "aa" bends the inner contour by 8 mm between neighbours) is kept, not averaged.
    On ICT (seeds 0-2) the lip landmarks' mean error fell from about 1.3 to 0.85 mm.
    """
    d = given - reference
    at = {i: k for k, i in enumerate(LIP_LANDMARKS)}
    neighbours = np.empty_like(d)
    for loop in (OUTER_LIP, INNER_LIP):
        rows = [at[i] for i in loop]
        neighbours[rows] = 0.5 * (np.roll(d[rows], 1, axis=0) + np.roll(d[rows], -1, axis=0))
    partner_of = {48: 60, 60: 48, 54: 64, 64: 54}
    corners = np.isin(LIP_LANDMARKS, list(partner_of))
    mirror = d[[at[LIP_MIRROR[i]] for i in LIP_LANDMARKS]]
    mirrored = mirror - 2 * (mirror @ lateral)[:, None] * lateral
    partner = d[[at[partner_of.get(i, i)] for i in LIP_LANDMARKS]]
    tolerance = params.lip_prior_tolerance_mm * 1e-3
    out = d.copy()
    for share, prediction in (
        (np.where(corners, 0.0, params.lip_contour_smoothing), neighbours),
        (np.full(len(d), params.lip_symmetry), mirrored),
        (np.where(corners, params.lip_corner_pairing, 0.0), partner),
    ):
        gap = prediction - d
        weight = share / (1 + (np.linalg.norm(gap, axis=1) / tolerance) ** 2)
        out += weight[:, None] * gap
    return reference + out


def lip_edge_height(
    landmark: np.ndarray, scan: Points, axes: tuple[np.ndarray, np.ndarray], sign: float
) -> float | None:
    """How far (metres, along the head's up axis, axes = (forward, up)) the edge of an open
    mouth's lip lies from a midline inner-lip `landmark`: the lowest (sign -1, the upper lip) or
    highest (sign +1, the lower lip) scan point in a column 3 mm wide and 5 mm deep about it,
    within 5 mm of it; None when fewer than 3 points lie there or the edge is more than
    EDGE_REACH_M away. On ICT's open visemes this edge was within 0.4 mm (upper) and 0.9 mm
    (lower) of the true iBUG 62 and 66, the given landmarks within 2.3."""
    fwd, up = axes
    side = np.cross(up, fwd)
    rel = scan - landmark
    band = (np.abs(rel @ side) < 0.0015) & (np.abs(rel @ fwd) < 0.0025) & (np.abs(rel @ up) < 0.005)
    if band.sum() < 3:
        return None
    height = rel[band] @ up
    edge = float(height.max() if sign > 0 else height.min())
    # further than a landmark's error goes, the edge is something else's: the demo's TH
    # tongue, out between the lips, stood 4.8 mm above its lower lip's 66
    return edge if abs(edge) <= EDGE_REACH_M else None


def onto_scan(
    points: Points, scan: Points, scan_normals: np.ndarray, max_m: float, k: int = 4
) -> tuple[Points, int]:
    """`points` (m, 3) moved along the scan's normal onto its local surface (the plane of the
    k nearest scan points), where all k lie within max_m and their normals agree (not across
    a crease or a fold).

    A landmark's error across the surface is one the scan can correct: left in, the landmark
    term held the lips off the scan by it (on ICT the fitted lip landmarks kept all of their
    1.5 mm perturbation, 0.6 mm of it along the normal). Returns (points, how many moved).
    """
    from scipy.spatial import cKDTree

    d, idx = cKDTree(scan).query(points, k=k)
    q = scan[idx].mean(axis=1)
    nq = scan_normals[idx].sum(axis=1)
    nq /= np.maximum(np.linalg.norm(nq, axis=1, keepdims=True), 1e-12)
    ok = (d.max(axis=1) < max_m) & ((scan_normals[idx] * nq[:, None]).sum(2).min(axis=1) > 0.7)
    out = points.copy()
    out[ok] -= ((points[ok] - q[ok]) * nq[ok]).sum(1, keepdims=True) * nq[ok]
    return out, int(ok.sum())


def loop_sides(loop_xyz: Points, axes: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(k,) +1 on the upper lip's arc of the inner-lip loop `loop_xyz` (k, 3) (in order), -1 on
    the lower lip's, 0 at the two corners (its vertices furthest left and right); axes
    (forward, up) of the head. By the loop's order, not by each vertex's height: a lower-lip
    rim vertex that stood up into the opening is still the lower lip's. Give it a loop whose
    lips are apart (the template's rest pose): in a fitted closed mouth the upper lip's rim,
    tucked in, can lie lower than the lower lip's, and the arcs were taken the wrong way
    round (the walk then went from the opening into the other lip)."""
    fwd, up = axes
    u = loop_xyz @ np.cross(up, fwd)
    i, j = sorted((int(np.argmin(u)), int(np.argmax(u))))
    side = np.zeros(len(loop_xyz))
    between = np.arange(i + 1, j)
    around = np.r_[np.arange(j + 1, len(loop_xyz)), np.arange(0, i)]
    if len(between) and len(around):
        higher = (loop_xyz[between] @ up).mean() > (loop_xyz[around] @ up).mean()
        side[between], side[around] = (1.0, -1.0) if higher else (-1.0, 1.0)
    return side


def lip_edges_in_view(
    scan: Points,
    scanner: np.ndarray,
    axes: tuple[np.ndarray, np.ndarray],
    rim: Points,
    side: np.ndarray,
    spacing_rad: float,
    window: float,
    jump: float,
    unit: float = 1.0,
) -> tuple[np.ndarray, Points]:
    """Where the scanner saw each lip's inner edge, for the rim vertices `rim` (m, 3) of the
    lip-opening loop: side (m,) +1 upper lip, -1 lower lip, 0 none (`loop_sides`); axes
    (forward, up) of the head; spacing_rad the scan's spacing as seen from the scanner.

    In the scanner's view a lip's edge over an open mouth is a depth discontinuity: the next
    sample past it lies on the teeth, the tongue or the back of the mouth, several millimetres
    further (the demo's TH: the upper lip's edge 497 mm from the scanner, the teeth next below
    it in the image 505, the cavity 555). Nothing else finds it: the teeth stand too close
    behind the lips for a depth threshold, and the given landmarks are eight points of a
    curved contour. For each rim vertex the scan points in its image column (about 3 mm wide)
    are walked from `window` out on its lip's own side toward the opening, from the first at
    the rim's depth (within 2 `jump`: on the lip, not already in the opening). Samples more
    than `jump` further than the lip's surface so far are passed over (a randomly sampled scan
    lets some of what lies behind a lip through); the lip ends where such samples alone fill a
    stretch of BEYOND_M, where no sample of it follows for GAP_M, or where the window holds no
    more of it (then the edge is its last sample in the vertex's own column, one spacing each
    side: the wide column's last one stands a millimetre or more into the opening where the
    edge slopes toward a corner). Something nearer in front of the lip (two samples more than
    `jump` nearer) ends the walk with no edge, and so does a lip that runs on to the window's
    end (a closed mouth's lips meet).
    Lengths in the caller's units, `unit` metres each (the module's constants are in metres).
    Returns (indices into rim with an edge, their edge points (t, 3)).
    """
    fwd, up = axes
    lateral = np.cross(up, fwd)
    rel, rim_rel = scan - scanner, rim - scanner
    dist, rim_dist = np.linalg.norm(rel, axis=1), np.linalg.norm(rim_rel, axis=1)
    ahead = np.maximum(-(rel @ fwd), 1e-12)  # the scanner looks along -forward
    rim_ahead = np.maximum(-(rim_rel @ fwd), 1e-12)
    ref = float(np.median(rim_ahead))  # image plane at the rim's distance
    a, b = (rel @ lateral) / ahead * ref, (rel @ up) / ahead * ref
    ra, rb = (rim_rel @ lateral) / rim_ahead * ref, (rim_rel @ up) / rim_ahead * ref
    spacing = spacing_rad * ref
    # A column about 3 mm wide and a gap of 2 mm: on a randomly sampled scan a column one
    # spacing wide has gaps of 2.5 spacings every few points (on ICT the lower lip's walk
    # stopped 5-10 mm short of its edge), and a scan on a grid has its rows a spacing apart.
    half_width = max(COLUMN_HALF_WIDTH_M / unit, 1.5 * spacing)
    gap = max(GAP_M / unit, 2.5 * spacing)
    narrow, beyond = spacing, max(BEYOND_M / unit, spacing)
    near = np.flatnonzero(
        (a > ra.min() - window)
        & (a < ra.max() + window)
        & (b > rb.min() - window)
        & (b < rb.max() + window)
    )
    a, b, dist = a[near], b[near], dist[near]
    found, points = [], []
    for j in np.flatnonzero(side != 0):
        along = a - ra[j]
        rise_all = -side[j] * (b - rb[j])  # toward the opening
        col = np.flatnonzero((np.abs(along) < half_width) & (np.abs(rise_all) < window))
        if len(col) < 4:
            continue
        col = col[np.argsort(rise_all[col])]  # from the lip's own side
        rise = rise_all[col]
        on_lip = np.flatnonzero(np.abs(dist[col] - rim_dist[j]) <= 2 * jump)
        if len(on_lip) == 0 or rise[on_lip[0]] > rise[0] + window / 2:
            continue  # the window starts in the opening, not on the lip
        first = int(on_lip[0])
        surface, last, edge, nearer, deeper = dist[col[first]], first, -1, 0, 0
        front = [first]
        for k in range(first + 1, len(col)):
            d = dist[col[k]]
            if d > surface + jump:
                # seen past the lip, or a sample of something behind it that the lip's own
                # sampling let through: past, once they alone fill a stretch of `beyond`
                deeper += 1
                if deeper >= 2 and rise[k] - rise[last] >= beyond:
                    edge = last
                    break
                continue
            if d < surface - jump:
                nearer += 1  # two in a row: something in front of the lip
                if nearer == 2:
                    break
                continue
            nearer = deeper = 0
            if rise[k] - rise[last] > gap:
                edge = last
                break
            surface, last = 0.5 * (surface + d), k
            front.append(k)
        else:
            if window - rise[last] > gap:
                edge = last  # the rest of the window holds no more of the lip
        if edge <= first:
            continue
        front = np.array(front)
        own = front[np.abs(along[col[front]]) < narrow]
        if len(own):
            edge = int(own[-1])
        found.append(j)
        points.append(scan[near[col[edge]]])
    return np.array(found, np.int64), np.array(points, np.float64).reshape(-1, 3)
