"""Mouth interior: place the template's teeth, tongue and cavity for one fitted viseme.

The paper's mouth-interior wireframes "deform and move with the mouth vertices of the face
model". Here:

* upper teeth move rigidly with the head: the similarity (Umeyama 1991) that takes the template's
  upper-face skin vertices (above the nose base) to their fitted positions;
* lower teeth and tongue move rigidly with the jaw. In the neutral (the rest pose) every row
  follows the head, at the template's height under its own inner lip (the upper row also at
  the template's depth behind it); in every other viseme
  the neutral's lower row and tongue turn about a hinge level with iBUG 0/16 and 8 cm behind
  the lips, by the angle that lays the neutral's chin onto this viseme's fitted skin
  (`jaw_angle`), then follow the head's motion since the neutral;
* the cavity is bound to the inner-lip vertices: each cavity vertex takes the displacement of
  the lip loop interpolated by inverse distance, faded with depth into a blend of the head and
  jaw motions, so the pouch follows the lips and stays attached to them;
* given the viseme's scan, the parts are then moved to where the scanner saw them through the
  opening (`fit_to_scan`): scan points inside the fitted inner-lip loop and behind the lips are
  the teeth, tongue and cavity of the person. First each rigid part takes the shift in the
  head's midsagittal plane that its rays agree with best (`visibility_shift`: a point seen
  behind the part on its ray says the part is not there, a point on its surface says it is),
  never out in front of the skin; on the demo's open visemes 85-244 rays went through the
  generic tongue before, 0-15 after. Then, seen along the head's forward axis, each such point
  is compared with the front-most teeth/tongue surface over it; each teeth row and the tongue
  moves rigidly along the axis by the median depth difference of the points it covers (a few
  rounds, capped; not a lower row or tongue seen nowhere, whose nearest points are the back of
  the mouth: it keeps the rays' place), and the cavity's vertices behind the opening take the
  depth of the points that no tooth or tongue explains (the back of the mouth), so what the
  photo shows through the opening lands on a surface at the right depth when bake projects
  it. Cavity vertices are kept behind the teeth and tongue, so that the pouch's roof does not
  hide the upper teeth;
* the upper row's depth comes from what the scanner saw first just under the upper inner lip
  (`align_upper_row`): the incisors' fronts, compared along the scanner's rays; matching the
  nearest surface does not move a row that starts a centimetre in front of them; then its
  sides are bent forward or back to the crowns seen in columns across the opening
  (`align_arch`: people's dental arches curve back at different rates);
* finally teeth and tongue that would stand in front of the fitted lips are pushed back along
  the head's -z axis until they clear the skin by `clearance_m` (the "no teeth through the
  lips" rule; the tongue's tip otherwise came out under the lower lip), and so is each cavity
  vertex that would (`behind_skin`; the pouch bends, so vertex by vertex).

Pure functions only; `fit` calls `place_interior`.
"""
from __future__ import annotations

import numpy as np

from stages.fit import mesh_query, skin_submesh, umeyama
from visemesh.formats import Points
from visemesh.registration.generic_face import CAVITY, LOWER_TEETH, SKIN, TONGUE, UPPER_TEETH
from visemesh.rendering.plots import inside_polygon

# Scan fitting of the interior (`fit_to_scan`), metres.
LIP_MARGIN_M = 0.0008     # scan points this close to the inner-lip loop (in 2D) are lip, not mouth
BEHIND_LIPS_M = 0.0015    # mouth points lie at least this far behind the nearby lip loop
MATCH_START_M, MATCH_END_M = 0.008, 0.003   # ICP match radius, first and last round
MAX_SHIFT_M = 0.012       # total rigid shift of one part
MIN_POINTS = 6            # a part moves only when at least this many points cover it
CAVITY_BEHIND_M = 0.0015  # the cavity stays this far behind the teeth and tongue
# The upper row's depth from the scan (`align_upper_row`), metres.
BAND_M = 0.005             # its front is read in a band this tall under the upper inner lip ...
BAND_HALF_WIDTH_M = 0.008  # ... and this far either side of the midline
ROW_BEHIND_LIP_M = 0.025   # a band front further behind the lip is the back of the mouth seen
                           # past a hidden row (rounded lips), not the row
ROW_BACK_M = 0.006         # ... and so is one further than this behind the row's own front
                           # (the demo's crowns were 0.6-2.7 mm behind it; ou's wall, 8.7)
# The upper row's arch from the scan (`align_arch`), metres.
ARCH_BIN_M = 0.003         # columns across the opening
ARCH_BACK_M = 0.004        # a column's front further behind the row is the mouth seen past it
MAX_ARCH_M = 0.012         # ... and one further in front is not the row either
ARCH_MIN_COLUMNS = 5
ARCH_TOLERANCE_M = 0.001   # a column this near the profile is never dropped as an outlier
ARCH_REACH_M = 0.005       # the profile's end slopes carried this far past the outer columns
# The rigid parts' shift from what the scanner saw past them (`visibility_shift`), metres.
VISIBILITY_PARTS = (UPPER_TEETH, TONGUE, LOWER_TEETH)
SEEN_TOLERANCE_M = 0.0015  # a scan point this near a part's surface on its ray is the part
SEARCH_M, SEARCH_STEP_M = 0.010, 0.001
COARSE_STEPS = 2
SHIFT_COST = 0.2           # scan points per millimetre of shift
UPPER_HEIGHT_COST = 3.0    # ... times this for the upper row's height: its height under the
                           # lip is better known than its depth behind it (on the demo the
                           # scan's depth steps moved it 0.6-2.7 mm, its height was within 0.2
                           # mm), so rays past its edge move it back before they move it up
MIN_SEEN_POINTS = 10       # fewer scan points on a part's surface do not count as seeing it
RASTER_M = 0.00025         # the view's raster, fine against the 1 mm steps
# The jaw's hinge: the condyles sit level with the top of the jaw line (iBUG 0 and 16), just in
# front of the ears, about 8 cm behind the lips.
JAW_PIVOT_BEHIND_LIPS_M = 0.080
JAW_MIN_DEG, JAW_MAX_DEG = -3.0, 35.0    # the hinge angles searched: at rest the teeth meet


def regions(template_vertices: Points, part: np.ndarray, landmarks: np.ndarray):
    """(upper (n,) bool, jaw (n,) bool): skin vertices that move with the head / the jaw."""
    v = template_vertices
    lm = v[landmarks]
    up = lm[27] - lm[8]
    up /= np.linalg.norm(up)
    side = lm[16] - lm[0]
    side -= (side @ up) * up
    side /= np.linalg.norm(side)
    h = (v - lm[33]) @ up
    skin = part == SKIN
    upper = skin & (h > 0.004)
    h_lip = (lm[57] - lm[33]) @ up
    h_chin = (lm[8] - lm[33]) @ up
    lateral = np.abs((v - lm[57]) @ side)
    half_mouth = 0.5 * abs((lm[54] - lm[48]) @ side)
    # The jaw's patch is the soft tissue over the bony chin, the lowest quarter between the
    # lower lip and the chin point: nearer the lip the skin moves with the lips as much as with
    # the jaw (on the demo subject, fitting the whole lip-to-chin patch found half the true
    # opening angle).
    jaw = skin & (h < h_chin + 0.25 * (h_lip - h_chin)) & (h > h_chin - 0.004) \
        & (lateral < 1.2 * half_mouth)
    return upper, jaw


def view_coords(points: Points, axis: np.ndarray, up: np.ndarray,
                centre: np.ndarray | None = None, scale_m: float = 1.0) -> np.ndarray:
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


def front_hit(vertices: Points, faces: np.ndarray, query: Points, axis: np.ndarray,
              up: np.ndarray, centre: np.ndarray | None = None, scale_m: float = 1.0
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
            z = (tri[c] @ axis)
            zq = np.where(inside, z[:, 0] + l1 * (z[:, 1] - z[:, 0]) + l2 * (z[:, 2] - z[:, 0]),
                          -np.inf)
            k = int(np.argmax(zq))
            depth[qi], hit[qi] = zq[k], c[k]
    return depth, hit


def skin_front_depth(skin_v: Points, skin_f: np.ndarray, query: Points, axis: np.ndarray,
                     up: np.ndarray) -> np.ndarray:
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
    except Exception:           # degenerate (a closed mouth: the loop is a line)
        return loop2


def mouth_points(scan: Points, loop_xyz: Points, axis: np.ndarray, up: np.ndarray,
                 centre: np.ndarray | None = None, scale_m: float = 1.0) -> np.ndarray:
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
    t = np.clip(((qi[:, None] - a[None]) * ab[None]).sum(2) / np.maximum((ab ** 2).sum(1), 1e-18),
                0, 1)
    dist = np.linalg.norm(qi[:, None] - (a[None] + t[..., None] * ab[None]), axis=2).min(1)
    loop2 = view_coords(loop_xyz, axis, up, centre, scale_m)
    _, near = cKDTree(loop2).query(qi, k=min(4, len(loop2)))
    lip_depth = (loop_xyz @ axis)[np.atleast_2d(near)].min(1)
    ok = (dist > LIP_MARGIN_M) & (scan[inside] @ axis < lip_depth - BEHIND_LIPS_M)
    out = np.zeros(len(scan), bool)
    out[np.flatnonzero(inside)[ok]] = True
    return out


def fit_to_scan(vertices: Points, faces: np.ndarray, part: np.ndarray, loop: np.ndarray,
                scan: Points, head_axis: np.ndarray, head_up: np.ndarray,
                scanner_m: np.ndarray, rounds: int = 6,
                upper_lip: int | None = None) -> tuple[Points, dict]:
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
    face_part = part[faces].max(axis=1)        # a cavity face on the lip loop is cavity
    rigid_f = faces[np.isin(face_part, (UPPER_TEETH, LOWER_TEETH, TONGUE))
                    & (part[faces].min(axis=1) > SKIN)]
    codes = (UPPER_TEETH, LOWER_TEETH, TONGUE)
    total = {code: np.zeros(3) for code in codes}
    fwd = head_axis - (head_axis @ head_up) * head_up
    fwd /= np.linalg.norm(fwd)
    skin_f = faces[np.all(part[faces] == SKIN, axis=1)]
    unseen = set()
    for code in VISIBILITY_PARTS:
        shift, vis = visibility_shift(out, faces[np.all(part[faces] == code, axis=1)], skin_f,
                                      pts, axis, up, head_up, fwd, **view,
                                      height_cost=UPPER_HEIGHT_COST if code == UPPER_TEETH
                                      else 1.0)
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
    bary = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1 / 3, 1 / 3, 1 / 3],
                     [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])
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
        out, report["upper_depth_m"] = align_upper_row(out, part, pts, upper_lip, head_up, axis,
                                                       up, **view)
        out, report["upper_arch"] = align_arch(out, faces, part, pts, upper_lip, head_up, axis,
                                               up, **view)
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


def _nearest_distance(vertices: Points, faces: np.ndarray, lo: np.ndarray, shape: tuple[int, int],
                      axis: np.ndarray, up: np.ndarray, centre: np.ndarray | None = None,
                      scale_m: float = 1.0) -> np.ndarray:
    """The distance along -`axis` (from the viewer) of the nearest of `faces` over each pixel
    of a RASTER_M grid whose first pixel sits at view coordinates `lo` (2,) (`view_coords`:
    a pinhole at `centre`, or orthographic); (h, w) float64, inf where no face covers it."""
    from stages.bake import rasterise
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


def visibility_shift(vertices: Points, part_faces: np.ndarray, skin_faces: np.ndarray,
                     pts: Points, axis: np.ndarray, up: np.ndarray, head_up: np.ndarray,
                     head_fwd: np.ndarray, centre: np.ndarray, scale_m: float,
                     height_cost: float = 1.0) -> tuple[np.ndarray, dict]:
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
    skin_depth = _nearest_distance(vertices, skin_faces, lo_s, (h_s, w_s), head_fwd,
                                   head_up).reshape(-1)
    dist_v = -(vertices[mine] @ head_fwd)

    def lookup(image, lo_px, shape, xy, shift2):
        col = np.rint((xy[:, 0] + shift2[0] - lo_px[0]) / RASTER_M).astype(int)
        row = np.rint((xy[:, 1] + shift2[1] - lo_px[1]) / RASTER_M).astype(int)
        return image[np.clip(row, 0, shape[0] - 1) * shape[1] + np.clip(col, 0, shape[1] - 1)]

    def in_front(t):
        over = lookup(skin_depth, lo_s, (h_s, w_s), qv, (t @ front_side, t @ head_up))
        return int(np.sum(dist_v - t @ head_fwd < over))

    allowed = in_front(np.zeros(3))     # the placement may start with a vertex in the lip

    def score(a, b):
        t = a * head_up + b * head_fwd
        if in_front(t) > allowed:
            return None                    # more of it would stand in front of the skin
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
            grid = [(np.clip(centre_ab[0] + a, -SEARCH_M, SEARCH_M),
                     np.clip(centre_ab[1] + b, -SEARCH_M, SEARCH_M)) for a in fine for b in fine]
        for a, b in grid:
            r = score(a, b)
            if r is not None and (best is None or r[0] < best[0]):
                best, centre_ab = r, (a, b)
    start = score(0.0, 0.0)
    report = {"shift_m": [round(float(c), 6) for c in best[1]], "rays_through": best[2],
              "seen": best[3]}
    if start is not None:
        report["rays_through_before"], report["seen_before"] = start[2], start[3]
    return best[1], report


def align_upper_row(vertices: Points, part: np.ndarray, pts: Points, upper_lip: int,
                    head_up: np.ndarray, axis: np.ndarray, up: np.ndarray, centre: np.ndarray,
                    scale_m: float) -> tuple[Points, float | None]:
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
    sel = (np.abs(q[:, 0] - lip2[0]) < BAND_HALF_WIDTH_M) & (q[:, 1] < lip2[1]) \
        & (q[:, 1] > lip2[1] - BAND_M)
    m = np.flatnonzero(part == UPPER_TEETH)
    cols = np.abs(view_coords(out[m], axis, up, centre, scale_m)[:, 0] - lip2[0]) \
        < BAND_HALF_WIDTH_M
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


def align_arch(vertices: Points, faces: np.ndarray, part: np.ndarray, pts: Points,
               upper_lip: int, head_up: np.ndarray, axis: np.ndarray, up: np.ndarray,
               centre: np.ndarray, scale_m: float) -> tuple[Points, dict | None]:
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
    residual = np.abs(diffs - np.array([_local_line(cols, diffs, i, 3, own=False)
                                        for i in range(len(cols))]))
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
        return (np.interp(xv, cols, smooth) - lo_slope * np.clip(cols[0] - xv, 0.0, ARCH_REACH_M)
                + hi_slope * np.clip(xv - cols[-1], 0.0, ARCH_REACH_M))
    xv = view_coords(out[m], axis, up, centre, scale_m)[:, 0] - lip2[0]
    flat = axis - (axis @ head_up) * head_up
    out[m] += profile(xv)[:, None] * (flat / (flat @ axis))[None, :]
    ends = profile(np.array([cols.min(), 0.0, cols.max()]))
    return out, {"columns": int(len(cols)), "dropped": dropped,
                 "move_m": [round(float(e), 6) for e in ends]}


def _hinge(theta: float, pivot: np.ndarray, side: np.ndarray):
    """The rotation by theta (radians) about the unit axis `side` through `pivot`, as a
    function (m, 3) -> (m, 3)."""
    k = np.array([[0.0, -side[2], side[1]], [side[2], 0.0, -side[0]], [-side[1], side[0], 0.0]])
    rot = np.eye(3) + np.sin(theta) * k + (1.0 - np.cos(theta)) * (k @ k)   # Rodrigues
    return lambda x: pivot + (x - pivot) @ rot.T


def jaw_pivot(rest: Points, lm: np.ndarray, s_r: float, r_r: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """(pivot (3,), side (3,) unit): the jaw's hinge for a fit `rest` (n, 3) of the template,
    whose iBUG landmarks are vertices `lm` (68,) and which the similarity (s_r, r_r) takes
    from the template's frame: level with iBUG 0/16 and JAW_PIVOT_BEHIND_LIPS_M behind the
    lips (scaled with the face), about the head's left-right axis."""
    side = r_r @ np.array([1.0, 0.0, 0.0])
    fwd = r_r @ np.array([0.0, 0.0, 1.0])
    ears = 0.5 * (rest[lm[0]] + rest[lm[16]])
    lips = 0.5 * (rest[lm[62]] + rest[lm[66]])
    return ears + ((lips - ears) @ fwd - JAW_PIVOT_BEHIND_LIPS_M * s_r) * fwd, side


def jaw_angle(chin: Points, distance, pivot: np.ndarray, side: np.ndarray) -> float:
    """The hinge angle (radians) about the axis `side` (unit, (3,)) through `pivot` that lays
    the neutral's chin vertices `chin` (k, 3) best onto a surface: `distance` maps points
    (m, 3) to their distances (m,) from it (the viseme's fitted skin brought into the
    neutral's head frame, or its scan).

    Shape, not correspondence: the fit's vertices slide along the smooth chin (on the demo's
    wide-open viseme most chin vertices had moved through half the angle the chin point had),
    but the surface itself is where the scan put it. A grid of whole degrees, then tenths around
    the best, minimising the trimmed mean squared distance.
    """
    def cost(theta):
        d = distance(_hinge(theta, pivot, side)(chin))
        return float(np.mean(np.sort(d)[: max(1, int(0.8 * len(d)))] ** 2))

    coarse = np.radians(np.arange(JAW_MIN_DEG, JAW_MAX_DEG + 1.0, 1.0))
    best = coarse[int(np.argmin([cost(t) for t in coarse]))]
    fine = best + np.radians(np.arange(-1.0, 1.01, 0.1))
    return float(fine[int(np.argmin([cost(t) for t in fine]))])


def place_interior(template: dict, fitted_skin_full: Points, mouth_loop: np.ndarray | None,
                   clearance_m: float = 0.0008, scan: Points | None = None,
                   scanner_m: np.ndarray | None = None,
                   reference: Points | None = None) -> tuple[Points, dict]:
    """Move the interior parts of `template` to follow the fitted skin.

    template         : template.npz arrays (vertices, faces, part, landmarks).
    fitted_skin_full : (n, 3) all template vertices with the skin ones already fitted (interior
                       rows are ignored).
    mouth_loop       : the inner-lip vertex loop the cavity is bound to (None: nearest skin
                       boundary vertices).
    scan             : (N, 3) this viseme's scan points, metres, or None: given, the parts are
                       moved to the depths it saw through the opening (`fit_to_scan`).
    scanner_m        : (3,) where the scanner stood (scanner.json), None: the scanner frame's
                       origin.
    reference        : (n, 3) the neutral viseme's fitted vertices, interior included, or None
                       when this is the neutral.

    The neutral is the rest pose: its teeth and tongue follow the head (a similarity of the
    upper face from the template), moved so that each row keeps the template's height under
    its lip, and the upper row its depth behind it as well. Every other viseme moves the
    neutral's interior: the upper row with the head's motion since the neutral, the lower row
    and tongue with a hinge whose angle lays the neutral's chin onto this fit's skin
    (`jaw_angle`). Comparing two fits of the same face measures motion only; comparing the
    template's chin with a fitted one also measured the difference in shape as a jaw rotation,
    and put the lower teeth 10-20 mm too high.
    Returns (vertices (n, 3) float64, report {"pushed_back_m": {...}, "poking_vertices": int,
    "jaw_deg": float}).
    """
    tv = np.asarray(template["vertices"], np.float64)
    part = np.asarray(template["part"])
    lm = np.asarray(template["landmarks"])
    out = np.array(fitted_skin_full, np.float64, copy=True)
    report = {"pushed_back_m": {}, "poking_vertices": 0}
    if not np.any(part != SKIN):
        return out, report
    upper, jaw = regions(tv, part, lm)
    s_h, r_h, t_h = umeyama(tv[upper], out[upper])          # template -> this fit
    up = r_h @ np.array([0.0, 1.0, 0.0])
    axis = r_h @ np.array([0.0, 0.0, 1.0])                 # the head's forward
    if reference is None:
        rest = tv
        head = lambda x: s_h * x @ r_h.T + t_h           # noqa: E731
        # Each row keeps the template's height under its lip: the upper row under the upper
        # inner lip (iBUG 62), the lower row and tongue under the lower one (66). The upper
        # row also keeps its depth behind that lip: placed by the upper face alone, the demo
        # subject's row came 7 mm further forward against its lips than the template's (lips
        # and skull sit differently from person to person), and the visemes whose scans see
        # no teeth kept it there. (The lower row's depth from its lip as well cost DD and kk
        # 1.9 and 3.6 dB of fidelity: dropped.)
        along = lambda d: float(d @ up) * up + float(d @ axis) * axis   # noqa: E731
        upper_drop = along(out[lm[62]] - head(tv[lm[62]]))
        lower_drop = float((out[lm[66]] - head(tv[lm[66]])) @ up) * up
        headf = lambda x: head(x) + upper_drop            # noqa: E731
        jawf = lambda x: head(x) + lower_drop             # noqa: E731
        report["jaw_deg"] = 0.0
    else:
        rest = np.asarray(reference, np.float64)
        s_r, r_r, t_r = umeyama(tv[upper], rest[upper])      # template -> neutral fit
        s_m, r_m, t_m = umeyama(rest[upper], out[upper])     # neutral fit -> this fit
        headf = lambda x: s_m * x @ r_m.T + t_m           # noqa: E731
        pivot, side = jaw_pivot(rest, lm, s_r, r_r)
        skin_ids, skin_sub_f = skin_submesh(template)
        back = (out[skin_ids] - t_m) @ r_m / s_m        # this skin, in the neutral's frame
        distance_to_skin = mesh_query(back, skin_sub_f)
        theta = jaw_angle(rest[jaw], lambda x: distance_to_skin(x)[0], pivot, side)
        hinge = _hinge(theta, pivot, side)
        jawf = lambda x: headf(hinge(x))                  # noqa: E731
        report["jaw_deg"] = round(float(np.degrees(theta)), 3)
    for code, move in ((UPPER_TEETH, headf), (LOWER_TEETH, jawf), (TONGUE, jawf)):
        m = part == code
        out[m] = move(rest[m])
    cav = part == CAVITY
    if cav.any():
        loop = np.asarray(mouth_loop) if mouth_loop is not None else None
        if loop is None or len(loop) == 0:
            loop = np.where(part == SKIN)[0]
        d = np.linalg.norm(tv[cav][:, None, :] - tv[loop][None, :, :], axis=2)
        w = 1.0 / np.maximum(d, 1e-4) ** 2
        w /= w.sum(1, keepdims=True)
        dmin = d.min(1)
        fade = np.clip(dmin / 0.02, 0.0, 1.0)[:, None]   # 0 at the lips, 1 from 20 mm back
        lm_v = tv[lm]
        up_t = lm_v[27] - lm_v[8]
        up_t /= np.linalg.norm(up_t)
        below = ((tv[cav] - lm_v[62]) @ up_t < 0).astype(float)[:, None]
        rigid = (1 - below) * headf(rest[cav]) + below * jawf(rest[cav])
        if reference is None:
            lip_shift = w @ (out[loop] - tv[loop])
            out[cav] = (1 - fade) * (tv[cav] + lip_shift) + fade * rigid
        else:
            lip_shift = w @ (out[loop] - headf(rest[loop]))
            out[cav] = rigid + (1 - fade) * lip_shift
    skin_f = template["faces"][np.all(part[template["faces"]] == SKIN, axis=1)]
    if scan is not None and mouth_loop is not None and len(mouth_loop) > 2:
        out, report["scan"] = fit_to_scan(out, np.asarray(template["faces"]), part,
                                          np.asarray(mouth_loop), np.asarray(scan, np.float64),
                                          axis, up, np.zeros(3) if scanner_m is None
                                          else np.asarray(scanner_m, np.float64),
                                          upper_lip=int(lm[62]) if lm[62] >= 0 else None)
    # No teeth or tongue in front of the lips: push each back along the head's -z (the tongue
    # too: on the demo it stood 6-59 vertices out through the lower lip and chin, in every
    # viseme, the neutral's included).
    for code in (UPPER_TEETH, LOWER_TEETH, TONGUE):
        m = np.where(part == code)[0]
        if len(m) == 0:
            continue
        front, excess = in_front_of_skin(out, m, skin_f, axis, up, clearance_m)
        push = float(max(excess.max(initial=0.0), 0.0))
        out[m] -= push * axis
        report["pushed_back_m"][str(code)] = push
        # The push runs along the view axis, so the skin in front of each tooth is the same.
        covered = np.isfinite(front)       # in the opening, teeth may show: that is not poking
        report["poking_vertices"] += int(np.sum(covered & (out[m] @ axis > front - 1e-6)))
    # Nor the cavity, vertex by vertex (it bends): bound to the lips, its pouch followed the
    # demo oh's rounded lips out through the skin under their corners (four dark specks in
    # every frame near oh) and FF's tucked lower lip (39 vertices, 2.5 mm out).
    out, report["cavity_pushed_back"] = behind_skin(out, np.where(part == CAVITY)[0], skin_f,
                                                     axis, up, clearance_m)
    return out, report


def behind_skin(vertices: Points, ids: np.ndarray, skin_f: np.ndarray, axis: np.ndarray,
                up: np.ndarray, clearance_m: float) -> tuple[Points, int]:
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


def in_front_of_skin(vertices: Points, ids: np.ndarray, skin_f: np.ndarray, axis: np.ndarray,
                     up: np.ndarray, clearance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(front, excess), (k,) each, for the vertices `ids`: the skin's front over each seen
    along `axis` (-inf where none covers it), and how far the vertex stands in front of the
    place clearance_m behind it (0 where no skin covers it)."""
    front = skin_front_depth(vertices, skin_f, vertices[ids], axis, up)
    excess = np.where(np.isfinite(front), (vertices[ids] @ axis) - (front - clearance_m), 0.0)
    return front, excess
