"""The mouth interior moved to where the scanner saw it through the opening.

`fit_to_scan`: each rigid part (teeth rows, tongue) takes the shift its rays agree with
(`visibility_shift`), then a trimmed point-to-surface ICP; the upper row's depth and arch
from the crowns seen under the upper lip (`align_upper_row`, `align_arch`); the cavity takes
the depth of the back of the mouth. See `visemesh.registration.interior` for the placement as
a whole.
"""

from __future__ import annotations

import numpy as np

from visemesh.formats import Points
from visemesh.geometry.raster import rasterise
from visemesh.registration.generic_face import CAVITY, LOWER_TEETH, SKIN, TONGUE, UPPER_TEETH
from visemesh.registration.mouth_view import front_hit, mouth_points, opening_polygon, view_coords
from visemesh.rendering.plots import inside_polygon

# Scan fitting of the interior (`fit_to_scan`), metres.
MATCH_START_M, MATCH_END_M = 0.008, 0.003  # ICP match radius, first and last round
MAX_SHIFT_M = 0.012  # total rigid shift of one part
MIN_POINTS = 6  # a part moves only when at least this many points cover it
CAVITY_BEHIND_M = 0.0015  # the cavity stays this far behind the teeth and tongue
# The upper row's depth from the scan (`align_upper_row`), metres.
BAND_M = 0.005  # its front is read in a band this tall under the upper inner lip ...
BAND_HALF_WIDTH_M = 0.008  # ... and this far either side of the midline
ROW_BEHIND_LIP_M = 0.025  # a band front further behind the lip is the back of the mouth seen
# past a hidden row (rounded lips), not the row
ROW_BACK_M = 0.006  # ... and so is one further than this behind the row's own front
# (the demo's crowns were 0.6-2.7 mm behind it; ou's wall, 8.7)
# The upper row's arch from the scan (`align_arch`), metres.
ARCH_BIN_M = 0.003  # columns across the opening
ARCH_BACK_M = 0.004  # a column's front further behind the row is the mouth seen past it
MAX_ARCH_M = 0.012  # ... and one further in front is not the row either
ARCH_MIN_COLUMNS = 5
ARCH_TOLERANCE_M = 0.001  # a column this near the profile is never dropped as an outlier
ARCH_REACH_M = 0.005  # the profile's end slopes carried this far past the outer columns
# The rigid parts' shift from what the scanner saw past them (`visibility_shift`), metres.
VISIBILITY_PARTS = (UPPER_TEETH, TONGUE, LOWER_TEETH)
SEEN_TOLERANCE_M = 0.0015  # a scan point this near a part's surface on its ray is the part
SEARCH_M, SEARCH_STEP_M = 0.010, 0.001
COARSE_STEPS = 2
SHIFT_COST = 0.2  # scan points per millimetre of shift
UPPER_HEIGHT_COST = 3.0  # ... times this for the upper row's height: its height under the
# lip is better known than its depth behind it (on the demo the
# scan's depth steps moved it 0.6-2.7 mm, its height was within 0.2
# mm), so rays past its edge move it back before they move it up
MIN_SEEN_POINTS = 10  # fewer scan points on a part's surface do not count as seeing it
RASTER_M = 0.00025  # the view's raster, fine against the 1 mm steps


def fit_to_scan(
    vertices: Points,
    faces: np.ndarray,
    part: np.ndarray,
    loop: np.ndarray,
    scan: Points,
    head_axis: np.ndarray,
    head_up: np.ndarray,
    scanner_m: np.ndarray,
    rounds: int = 6,
    upper_lip: int | None = None,
) -> tuple[Points, dict]:
    """Move teeth, tongue and cavity to the depths the scan saw through the mouth opening.

    vertices : (n, 3) metres, interior already placed rigidly; faces (m, 3); part (n,) codes;
    loop : (k,) inner-lip loop vertex ids; scan : (N, 3) metres; head_axis, head_up : (3,) the
    head's forward and up directions; scanner_m : (3,) where the scanner stood; upper_lip : the
    vertex id of the upper inner-lip midpoint (iBUG 62), given: the upper row is then set to
    the depth seen just under it (`align_upper_row`). Everything is
    compared along the scanner's rays through the mouth (depth = distance toward the scanner),
    and the parts move along the ray through the mouth's centre. Returns (vertices, report).
    """
    from scipy.spatial import cKDTree

    out = np.array(vertices, np.float64, copy=True)
    centre = np.asarray(scanner_m, np.float64)
    mouth = out[loop].mean(axis=0)
    axis = centre - mouth
    scale = float(np.linalg.norm(axis))
    axis /= scale
    up = head_up - (head_up @ axis) * axis
    up /= np.linalg.norm(up)
    view = dict(centre=centre, scale_m=scale)
    inmouth = mouth_points(scan, out[loop], axis, up, **view)
    pts = scan[inmouth]
    d_scan = pts @ axis
    report = {"mouth_points": int(len(pts)), "shift_m": {}, "cavity_vertices_moved": 0}
    if len(pts) < MIN_POINTS:
        return out, report
    face_part = part[faces].max(axis=1)  # a cavity face on the lip loop is cavity
    rigid_f = faces[
        np.isin(face_part, (UPPER_TEETH, LOWER_TEETH, TONGUE)) & (part[faces].min(axis=1) > SKIN)
    ]
    codes = (UPPER_TEETH, LOWER_TEETH, TONGUE)
    total = {code: np.zeros(3) for code in codes}
    fwd = head_axis - (head_axis @ head_up) * head_up
    fwd /= np.linalg.norm(fwd)
    skin_f = faces[np.all(part[faces] == SKIN, axis=1)]
    unseen = set()
    for code in VISIBILITY_PARTS:
        shift, vis = visibility_shift(
            out,
            faces[np.all(part[faces] == code, axis=1)],
            skin_f,
            pts,
            axis,
            up,
            head_up,
            fwd,
            **view,
            height_cost=UPPER_HEIGHT_COST if code == UPPER_TEETH else 1.0,
        )
        out[part == code] += shift
        total[code] = shift
        report.setdefault("visibility", {})[str(code)] = vis
        if vis and vis["seen"] < MIN_SEEN_POINTS and code != UPPER_TEETH:
            # Out of the rays' way and seen nowhere: the nearest points below are the back of
            # the mouth, and they pulled the demo E's lower teeth back up into the opening
            # (9 mm down by the rays, 2.6 after), where the camera then saw them. The upper
            # row, placed with the head, keeps its matching (without it CH lost 2 dB, RR 1).
            unseen.add(code)
    # Samples on the rigid parts' triangles (corners, centre and three inner points): their
    # vertices alone are centimetres apart along the dental arch.
    bary = np.array(
        [
            [1, 0, 0],
            [0, 1, 0],
            [0, 0, 1],
            [1 / 3, 1 / 3, 1 / 3],
            [2 / 3, 1 / 6, 1 / 6],
            [1 / 6, 2 / 3, 1 / 6],
            [1 / 6, 1 / 6, 2 / 3],
        ]
    )
    sample_part = np.repeat(part[rigid_f[:, 0]], len(bary))
    dist = np.full(len(pts), np.inf)
    for radius in np.linspace(MATCH_START_M, MATCH_END_M, rounds):
        # Trimmed point-to-surface ICP, one translation per part: each mouth point pulls the
        # part whose surface is nearest, if within `radius` (shrinking over the rounds, so that
        # the back of the mouth stops pulling the teeth once they are in place).
        samples = np.einsum("sj,mjk->msk", bary, out[rigid_f]).reshape(-1, 3)
        dist, near = cKDTree(samples).query(pts)
        owner = sample_part[near]
        for code in codes:
            if code in unseen:
                continue
            sel = (owner == code) & (dist < radius)
            if sel.sum() < MIN_POINTS:
                continue
            keep = sel & (dist <= np.percentile(dist[sel], 80))
            step = (pts[keep] - samples[near[keep]]).mean(axis=0)
            shift = total[code] + step
            norm = float(np.linalg.norm(shift))
            if norm > MAX_SHIFT_M:
                shift *= MAX_SHIFT_M / norm
            out[part == code] += shift - total[code]
            total[code] = shift
    report["shift_m"] = {str(k): [round(float(c), 6) for c in v] for k, v in total.items()}
    if upper_lip is not None:
        out, report["upper_depth_m"] = align_upper_row(
            out, part, pts, upper_lip, head_up, axis, up, **view
        )
        out, report["upper_arch"] = align_arch(
            out, faces, part, pts, upper_lip, head_up, axis, up, **view
        )
    # The cavity: the points that no tooth or tongue explains are the back of the mouth.
    samples = np.einsum("sj,mjk->msk", bary, out[rigid_f]).reshape(-1, 3)
    dist, _ = cKDTree(samples).query(pts)
    depth, _ = front_hit(out, rigid_f, pts, axis, up, **view)
    back = (dist > MATCH_END_M) & ~(d_scan > depth)
    cav = np.flatnonzero(part == CAVITY)
    if len(cav) == 0:
        return out, report
    c2 = view_coords(out[cav], axis, up, **view)
    cd = out[cav] @ axis
    new = cd.copy()
    if back.sum() >= MIN_POINTS:
        b2, bd = view_coords(pts[back], axis, up, **view), d_scan[back]
        k = min(6, len(b2))
        dist, nn = cKDTree(b2).query(c2, k=k)
        dist, nn = np.atleast_2d(dist.T).T, np.atleast_2d(nn.T).T
        w = 1.0 / np.maximum(dist, 2e-4) ** 2
        target = (w * bd[nn]).sum(1) / w.sum(1)
        # Full weight over the seen back of the mouth, fading out 4 mm beyond it (the pouch's
        # hidden walls keep their shape).
        in_open = inside_polygon(opening_polygon(view_coords(out[loop], axis, up, **view)), c2)
        fade = np.clip(1.0 - (dist[:, 0] - 0.001) / 0.004, 0.0, 1.0) * in_open
        new = cd + fade * (target - cd)
    # Keep the cavity behind the teeth and tongue over it: its roof must not hide them.
    over, _ = front_hit(out, rigid_f, out[cav], axis, up, **view)
    new = np.where(np.isfinite(over), np.minimum(new, over - CAVITY_BEHIND_M), new)
    changed = np.abs(new - cd) > 1e-6
    out[cav] += (new - cd)[:, None] * axis
    report["cavity_vertices_moved"] = int(changed.sum())
    return out, report


def _nearest_distance(
    vertices: Points,
    faces: np.ndarray,
    lo: np.ndarray,
    shape: tuple[int, int],
    axis: np.ndarray,
    up: np.ndarray,
    centre: np.ndarray | None = None,
    scale_m: float = 1.0,
) -> np.ndarray:
    """The distance along -`axis` (from the viewer) of the nearest of `faces` over each pixel
    of a RASTER_M grid whose first pixel sits at view coordinates `lo` (2,) (`view_coords`:
    a pinhole at `centre`, or orthographic); (h, w) float64, inf where no face covers it."""
    h, w = shape
    used = np.unique(faces)
    remap = np.zeros(len(vertices), np.int64)
    remap[used] = np.arange(len(used))
    v2 = (view_coords(vertices[used], axis, up, centre, scale_m) - lo) / RASTER_M
    dist = -(vertices[used] @ axis) + (0.0 if centre is None else float(centre @ axis))
    f = remap[faces]
    pix, _, _, z = rasterise(v2[f], w, h, dist[f])
    out = np.full(w * h, np.inf)
    np.minimum.at(out, pix, z)
    return out.reshape(h, w)


def _grid(xy: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
    """A RASTER_M grid over view coordinates xy (k, 2) and SEARCH_M around: (first pixel's
    coordinates (2,), (rows, columns))."""
    lo = xy.min(axis=0) - SEARCH_M - 2 * RASTER_M
    w, h = np.ceil((xy.max(axis=0) + SEARCH_M + 2 * RASTER_M - lo) / RASTER_M).astype(int) + 1
    return lo, (int(h), int(w))


def visibility_shift(
    vertices: Points,
    part_faces: np.ndarray,
    skin_faces: np.ndarray,
    pts: Points,
    axis: np.ndarray,
    up: np.ndarray,
    head_up: np.ndarray,
    head_fwd: np.ndarray,
    centre: np.ndarray,
    scale_m: float,
    height_cost: float = 1.0,
) -> tuple[np.ndarray, dict]:
    """The shift (3,) of one rigid part (its faces `part_faces`) that agrees best with what the
    scanner saw through the mouth opening (`pts`, (p, 3) metres).

    A scan point seen more than SEEN_TOLERANCE_M behind the part's surface on its ray is a ray
    that passed through where the part stands: the part is not there (counted against). A point
    within SEEN_TOLERANCE_M of that surface is the part seen (counted for, from
    MIN_SEEN_POINTS such points: a few are no sighting). The nearest-point
    ICP that follows cannot tell these apart: from a start a centimetre off (a generic tongue
    lying higher than this person's) the nearest points are the back of the mouth, and the
    part stays in the way of what the scanner saw past it. Shifts in the head's midsagittal
    plane (`head_up`, `head_fwd`) up to SEARCH_M (a COARSE_STEPS * SEARCH_STEP_M grid, then
    SEARCH_STEP_M steps around its best), each mm costing SHIFT_COST points (a part seen
    nowhere stays near its place; a mm of height `height_cost` times that), and none that
    brings more of the part's vertices in front of the skin (`skin_faces`, seen along the
    head's axis) than stood there before: the tongue must not come out under the lip. Along
    the scanner's rays a small shift moves the image and the depth alike, so the part is
    rasterised once. Returns (shift (3,), report).
    """
    if len(part_faces) == 0 or len(pts) < MIN_POINTS:
        return np.zeros(3), {}
    side = np.cross(up, axis)
    view = dict(axis=axis, up=up, centre=centre, scale_m=scale_m)
    mine = np.unique(part_faces)
    q = view_coords(pts, **view)
    lo, (h, w) = _grid(np.r_[q, view_coords(vertices[mine], **view)])
    part_depth = _nearest_distance(vertices, part_faces, lo, (h, w), **view).reshape(-1)
    dist_p = (centre - pts) @ axis
    # The skin check looks along the head's own axis: from the scanner, above the face, the
    # lower lip hides a tongue that comes out under it.
    front_side = np.cross(head_up, head_fwd)
    qv = view_coords(vertices[mine], head_fwd, head_up)
    lo_s, (h_s, w_s) = _grid(qv)
    skin_depth = _nearest_distance(
        vertices, skin_faces, lo_s, (h_s, w_s), head_fwd, head_up
    ).reshape(-1)
    dist_v = -(vertices[mine] @ head_fwd)

    def lookup(image, lo_px, shape, xy, shift2):
        col = np.rint((xy[:, 0] + shift2[0] - lo_px[0]) / RASTER_M).astype(int)
        row = np.rint((xy[:, 1] + shift2[1] - lo_px[1]) / RASTER_M).astype(int)
        return image[np.clip(row, 0, shape[0] - 1) * shape[1] + np.clip(col, 0, shape[1] - 1)]

    def in_front(t):
        over = lookup(skin_depth, lo_s, (h_s, w_s), qv, (t @ front_side, t @ head_up))
        return int(np.sum(dist_v - t @ head_fwd < over))

    allowed = in_front(np.zeros(3))  # the placement may start with a vertex in the lip

    def score(a, b):
        t = a * head_up + b * head_fwd
        if in_front(t) > allowed:
            return None  # more of it would stand in front of the skin
        hit = lookup(part_depth, lo, (h, w), q, (-(t @ side), -(t @ up))) - t @ axis
        through = int(np.sum(hit < dist_p - SEEN_TOLERANCE_M))
        seen = int(np.sum(np.abs(hit - dist_p) <= SEEN_TOLERANCE_M))
        # a few points are no sighting (three stray ones drew the demo aa's lower teeth 10 mm
        # back into the mouth)
        credit = seen if seen >= MIN_SEEN_POINTS else 0
        cost = SHIFT_COST * np.hypot(height_cost * a, b) / SEARCH_STEP_M
        return through - credit + cost, t, through, seen

    # Coarse (COARSE_STEPS steps) then fine around the best: the cost is smooth at that scale.
    coarse = np.arange(-SEARCH_M, SEARCH_M + 1e-9, COARSE_STEPS * SEARCH_STEP_M)
    best, centre_ab = None, (0.0, 0.0)
    for grid in ([(a, b) for a in coarse for b in coarse], None):
        if grid is None:
            fine = np.arange(-COARSE_STEPS, COARSE_STEPS + 1) * SEARCH_STEP_M
            grid = [
                (
                    np.clip(centre_ab[0] + a, -SEARCH_M, SEARCH_M),
                    np.clip(centre_ab[1] + b, -SEARCH_M, SEARCH_M),
                )
                for a in fine
                for b in fine
            ]
        for a, b in grid:
            r = score(a, b)
            if r is not None and (best is None or r[0] < best[0]):
                best, centre_ab = r, (a, b)
    start = score(0.0, 0.0)
    report = {
        "shift_m": [round(float(c), 6) for c in best[1]],
        "rays_through": best[2],
        "seen": best[3],
    }
    if start is not None:
        report["rays_through_before"], report["seen_before"] = start[2], start[3]
    return best[1], report


def align_upper_row(
    vertices: Points,
    part: np.ndarray,
    pts: Points,
    upper_lip: int,
    head_up: np.ndarray,
    axis: np.ndarray,
    up: np.ndarray,
    centre: np.ndarray,
    scale_m: float,
) -> tuple[Points, float | None]:
    """Move the upper teeth along the scanner's ray to the depth of the crowns it saw.

    vertices (n, 3) metres; part (n,) codes; pts (p, 3) the scan points seen through the
    opening (`mouth_points`); upper_lip the vertex id of the upper inner-lip midpoint; head_up
    (3,) the head's up; axis, up, centre, scale_m the scanner's view (`view_coords`).

    Just under the upper inner lip the scanner sees the incisors first: the front-most points
    (the mean of the three front-most, against outliers) in a band BAND_M tall and
    2 BAND_HALF_WIDTH_M wide there are the row's front, and the row moves so that its own
    front-most vertex over the same columns has that depth. The move goes along the ray made
    square to the head's up, so that it does not change the row's height. Nothing moves with
    fewer than MIN_POINTS in the band or when their front lies more than ROW_BEHIND_LIP_M
    behind the lip or ROW_BACK_M behind the row's own front (the row is hidden behind a
    rounded lip; the scanner saw past it).
    Returns (vertices, the depth change in metres or None).
    """
    out = np.array(vertices, np.float64, copy=True)
    q = view_coords(pts, axis, up, centre, scale_m)
    lip2 = view_coords(out[[upper_lip]], axis, up, centre, scale_m)[0]
    sel = (
        (np.abs(q[:, 0] - lip2[0]) < BAND_HALF_WIDTH_M)
        & (q[:, 1] < lip2[1])
        & (q[:, 1] > lip2[1] - BAND_M)
    )
    m = np.flatnonzero(part == UPPER_TEETH)
    cols = (
        np.abs(view_coords(out[m], axis, up, centre, scale_m)[:, 0] - lip2[0]) < BAND_HALF_WIDTH_M
    )
    if sel.sum() < MIN_POINTS or not cols.any():
        return out, None
    front = float(np.sort(pts[sel] @ axis)[-3:].mean())
    if front < float(out[upper_lip] @ axis) - ROW_BEHIND_LIP_M:
        return out, None
    change = front - float((out[m[cols]] @ axis).max())
    if change < -ROW_BACK_M:
        # the back of the mouth seen past a row that the lips hide from the scanner: the
        # demo's ou, lips rounded forward, had its row sent 15 mm back, out of the camera's view
        return out, None
    flat = axis - (axis @ head_up) * head_up
    out[m] += change * flat / (flat @ axis)
    return out, round(change, 6)


def _local_line(x: np.ndarray, y: np.ndarray, i: int, half: int, own: bool) -> float:
    """The least-squares line through (x, y)[i - half : i + half + 1] (without i itself unless
    `own`), evaluated at x[i]; x sorted. Two points or fewer: their mean."""
    j = np.arange(max(0, i - half), min(len(x), i + half + 1))
    if not own:
        j = j[j != i]
    if len(j) <= 2:
        return float(np.mean(y[j]))
    slope, intercept = np.polyfit(x[j], y[j], 1)
    return float(slope * x[i] + intercept)


def align_arch(
    vertices: Points,
    faces: np.ndarray,
    part: np.ndarray,
    pts: Points,
    upper_lip: int,
    head_up: np.ndarray,
    axis: np.ndarray,
    up: np.ndarray,
    centre: np.ndarray,
    scale_m: float,
) -> tuple[Points, dict | None]:
    """Bend the upper row's sides forward or back to the crowns the scanner saw along the arch.

    Arguments as `align_upper_row` (faces (m, 3) the template's). `align_upper_row` sets the
    incisors' depth; people's dental arches differ in how fast they curve back from there (the
    demo subject's crowns 25 mm out are 12.5 mm behind the incisors, ICT-FaceKit's 22.5), and
    where the row curves back too fast the photo's teeth at the corners of the opening land on
    the cavity. In columns ARCH_BIN_M wide across the opening, the front-most points (the mean
    of the three front-most) in the band BAND_M under the upper lip are the row's front there,
    and each is compared with the row's own surface on the same rays. The differences, a
    column trusted only where it lies within ARCH_BACK_M behind the row (further is the back of
    the mouth seen past it) and within MAX_ARCH_M in front, and not standing out of their
    neighbours (a lip corner, the back of the mouth), are smoothed into a profile across the
    arch (a line through each column and two either side) that moves every upper-teeth vertex
    along the ray square to the head's up by the profile at its own column, linear between
    columns, carried on with its end slopes for ARCH_REACH_M past the outermost and then held.
    Returns (vertices, {"columns": used, "dropped": n, "move_m": [the profile at the left end,
    the centre, the right end]} or None when fewer than ARCH_MIN_COLUMNS columns saw the row).
    """
    out = np.array(vertices, np.float64, copy=True)
    m = np.flatnonzero(part == UPPER_TEETH)
    row_f = faces[np.all(part[faces] == UPPER_TEETH, axis=1)]
    if len(m) == 0 or len(row_f) == 0 or len(pts) < MIN_POINTS:
        return out, None
    q = view_coords(pts, axis, up, centre, scale_m)
    lip2 = view_coords(out[[upper_lip]], axis, up, centre, scale_m)[0]
    band = (q[:, 1] < lip2[1]) & (q[:, 1] > lip2[1] - BAND_M)
    ours, _ = front_hit(out, row_f, pts, axis, up, centre, scale_m)
    x = q[:, 0] - lip2[0]
    depth = pts @ axis
    cols, diffs = [], []
    for lo in np.arange(np.floor(x.min() / ARCH_BIN_M), np.ceil(x.max() / ARCH_BIN_M)) * ARCH_BIN_M:
        sel = np.flatnonzero(band & (x >= lo) & (x < lo + ARCH_BIN_M) & np.isfinite(ours))
        if len(sel) < 3:
            continue
        front = sel[np.argsort(depth[sel])[-3:]]
        diff = float(np.mean(depth[front] - ours[front]))
        if -ARCH_BACK_M <= diff <= MAX_ARCH_M:
            cols.append(float(np.mean(x[front])))
            diffs.append(diff)
    if len(cols) < ARCH_MIN_COLUMNS:
        return out, None
    order = np.argsort(cols)
    cols, diffs = np.array(cols)[order], np.array(diffs)[order]
    # A column whose front is a lip corner or the back of the mouth stands out of the line
    # through its neighbours: dropped.
    residual = np.abs(
        diffs - np.array([_local_line(cols, diffs, i, 3, own=False) for i in range(len(cols))])
    )
    keep = residual <= max(3.0 * 1.4826 * float(np.median(residual)), ARCH_TOLERANCE_M)
    if keep.sum() < ARCH_MIN_COLUMNS:
        return out, None
    dropped = int((~keep).sum())
    cols, diffs = cols[keep], diffs[keep]
    # Smoothed by a line through each column and its two neighbours either side, which keeps
    # the profile's rise toward the corners (a median or [1 2 1] average flattened it there,
    # and a polynomial through all the columns overshot by 5 mm past the outermost one).
    smooth = np.array([_local_line(cols, diffs, i, 2, own=True) for i in range(len(cols))])
    # Past the outermost columns the profile goes on with its end slopes for ARCH_REACH_M,
    # then is held: two arches part smoothly toward the back, and the last column is often a
    # few millimetres short of the corner, where the lips hide the row from the scanner.
    lo_slope = (smooth[1] - smooth[0]) / max(cols[1] - cols[0], 1e-6)
    hi_slope = (smooth[-1] - smooth[-2]) / max(cols[-1] - cols[-2], 1e-6)

    def profile(xv):
        return (
            np.interp(xv, cols, smooth)
            - lo_slope * np.clip(cols[0] - xv, 0.0, ARCH_REACH_M)
            + hi_slope * np.clip(xv - cols[-1], 0.0, ARCH_REACH_M)
        )

    xv = view_coords(out[m], axis, up, centre, scale_m)[:, 0] - lip2[0]
    flat = axis - (axis @ head_up) * head_up
    out[m] += profile(xv)[:, None] * (flat / (flat @ axis))[None, :]
    ends = profile(np.array([cols.min(), 0.0, cols.max()]))
    return out, {
        "columns": int(len(cols)),
        "dropped": dropped,
        "move_m": [round(float(e), 6) for e in ends],
    }
