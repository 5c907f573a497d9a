"""Lip features found on a scan's geometry: landmarks for a fit that was given none.

A surface distance cannot tell lips that slid along the face from lips in the right place, so a
fit with no landmarks needs correspondences from somewhere. A profile of the face (the
front-most scan points in a thin vertical band, seen side-on) carries them: below the nose it
runs through the subnasale (a hollow), the upper lip (a bulge), the lips' meeting line or the
mouth's opening, the lower lip (a bulge), the mentolabial sulcus (a hollow) and the chin (a
bulge). Profiles are read on the midline and on a line either side through iBUG 50/58 and
52/56 (`COLUMNS`). The same detector runs on the template's surface and on the scan:

* each bulge or hollow found on both pulls the template vertex at the template's to the scan's;
* the opening's top and bottom edges are the inner lip's landmarks on that line (62 and 66 on
  the midline); a closed mouth's meeting line takes both;
* the outer lip's landmarks (the vermilion borders, 51/57 on the midline) sit at the template's
  share of the way between a lip's bulge and the hollow beyond it;
* the mouth's corners (48, 54) are where the lips' line, followed sideways from the midline on
  a front depth image, ends (`mouth_corners`): a closed mouth's crease where it is less than
  CREASE_FRACTION as deep as near the midline (the cheek's shallow fold beyond the corner goes
  on); 60 and 64 keep their offset from them. They are found before the side lines are read:
  where the mouth widened, those lines are read as much further out (the lips stretch evenly
  between their corners).

Each feature is searched near where the current start puts it (within `window_m`), as the
extremum of the profile after removing a linear trend, so that a head pitched differently
from the template does not move it. What this cannot see: a closed mouth with no crease (the
corners), lips tucked out of the scanner's sight, a wide opening's corners above its middle.

The profiles themselves are read by `visemesh.registration.lip_profiles`. Pure functions
only; `visemesh.registration.fit` calls `template_features` and `scan_lip_landmarks`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from visemesh.formats import Faces, Points
from visemesh.registration.lip_profiles import (
    GAP_BEHIND_M,
    ProfileFrame,
    drop_hidden,
    fill_missing,
    predicted_heights,
    profile_features,
    read_profile,
    surface_points,
)

PIXEL_M = 0.0005  # the front depth image's pixel
CREASE_REACH_M = 0.004  # a crease's hollowness is measured against the front this far away
CREASE_MIN_M = 0.0004  # the lips' line ends where it is less hollow than this
CREASE_FRACTION = 0.4  # ... or than this share of its depth near the midline (closed)
CREASE_REFERENCE_COLUMNS = 10  # ... measured over this many columns from the midline
OPENING_MIN_M = 0.002  # an opening is followed as one while it is this hollow
OPENING_SKIP_M = 0.008  # ... or while it is again within this far (`_opening_ahead`)
CREASE_OPENING_M = 0.003  # an opening less tall than this on the midline is followed as a
# crease (ICT's FF, its lower lip tucked a step behind the upper
# with no height between: as an opening its corners came out 2.5
# mm too wide, past CREASE_MIN_M alone)


def front_depth_image(
    points: Points, frame: ProfileFrame, half_width_m: float, v_top: float, v_bottom: float
) -> np.ndarray:
    """(rows, cols) the front-most depth per PIXEL_M pixel seen along frame.forward, row 0 at
    v_top, column 0 at u = -half_width_m; pixels far behind their 2.5 mm neighbourhood's front
    (what the scanner saw through gaps) and empty ones take the nearest kept pixel's depth."""
    from scipy.ndimage import distance_transform_edt, maximum_filter

    u, v, d = frame.to_profile(points)
    rows = int(np.ceil((v_top - v_bottom) / PIXEL_M))
    cols = int(np.ceil(2 * half_width_m / PIXEL_M))
    r = np.floor((v_top - v) / PIXEL_M).astype(np.int64)
    c = np.floor((u + half_width_m) / PIXEL_M).astype(np.int64)
    inside = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
    img = np.full((rows, cols), -np.inf)
    np.maximum.at(img, (r[inside], c[inside]), d[inside])
    front = maximum_filter(img, size=5)
    keep = np.isfinite(img) & (img >= front - GAP_BEHIND_M)
    if not keep.any():
        return np.full((rows, cols), np.nan)
    idx = distance_transform_edt(~keep, return_distances=False, return_indices=True)
    return img[tuple(idx)]


def hollowness(img: np.ndarray, reach_m: float) -> np.ndarray:
    """(rows, cols) metres: how far each pixel of a depth image lies behind the lower of the
    front-most depths within reach_m above and below it in its column: about zero on a slope
    or a bulge, a crease's depth where the lips meet, the teeth's depth behind the lips in an
    opening no taller than about twice reach_m."""
    reach = max(1, int(reach_m / PIXEL_M))
    above = np.full(img.shape, -np.inf)
    below = np.full(img.shape, -np.inf)
    for k in range(1, reach + 1):
        above[k:] = np.fmax(above[k:], img[:-k])
        below[:-k] = np.fmax(below[:-k], img[k:])
    out = np.minimum(above, below) - img
    out[~np.isfinite(out)] = 0.0
    return out


def _opening_ahead(wide: np.ndarray, row: int, col: int, step: int) -> tuple[int, int] | None:
    """(row, col): the first column within OPENING_SKIP_M beyond `col` (direction `step`) where
    the opening (`wide` hollowness at least OPENING_MIN_M) holds `row` with its middle within
    2 pixels of it; None where none does. At the height it was followed at, not near it: on the
    demo's "aa" the deep part of the opening, below the teeth, began a pixel lower, its middle
    10 pixels lower, and its end, 10 mm down the lower lip, was taken for the corners."""
    for c in range(col + step, col + step * (int(OPENING_SKIP_M / PIXEL_M) + 1), step):
        if not 0 <= c < wide.shape[1]:
            return None
        extent = _opening_extent(wide, row, c)
        if extent is not None:
            return (row, c) if abs(sum(extent) / 2 - row) <= 2 else None
    return None


def _opening_extent(wide: np.ndarray, row: int, col: int) -> tuple[int, int] | None:
    """(top row, bottom row) of the opening (`wide` hollowness at least OPENING_MIN_M) in
    column `col` through `row`, or None where `row` is not in it."""
    inside = wide[:, col] >= OPENING_MIN_M
    if not inside[row]:
        return None
    top, bottom = row, row
    while top > 0 and inside[top - 1]:
        top -= 1
    while bottom < len(inside) - 1 and inside[bottom + 1]:
        bottom += 1
    return top, bottom


def _meeting_point(edges: list, col: int, step: int) -> tuple[int, int] | None:
    """(row, col) where the opening's top and bottom edges (`edges` [(col, top row, bottom
    row)] over its last columns) meet when extended by straight lines, if that is within
    5 mm beyond column `col`; else None."""
    if len(edges) < 3:
        return None
    c, top, bottom = (np.array(x, np.float64) for x in zip(*edges))
    kt, bt = np.polyfit(c, top, 1)
    kb, bb = np.polyfit(c, bottom, 1)
    if abs(kt - kb) < 1e-9:
        return None
    c_meet = (bb - bt) / (kt - kb)
    if not 0 <= (c_meet - col) * step <= 0.005 / PIXEL_M:
        return None
    return int(round(kt * c_meet + bt)), int(round(c_meet))


def lip_line_ends(
    depth_image: np.ndarray, row: int, centre_col: int, opening_m: float = 0.0
) -> tuple[tuple[int, int], tuple[int, int]] | None:
    """((row, col) at -u, (row, col) at +u): where the lips' line ends on either side.

    The line (the lips' meeting crease, or the opening) is followed outward from `row` at
    `centre_col`: in each column the most hollow pixel (`hollowness`) within a pixel of the row
    before. It ends where it is less hollow than CREASE_MIN_M three columns in a row (a closed
    mouth's crease also where less than CREASE_FRACTION of its median hollowness over the
    CREASE_REFERENCE_COLUMNS + 1 columns nearest the midline: a cheek's fold carries on beyond
    the corner). An opening
    `opening_m` tall on the midline is followed by its middle (on a hollowness measured that
    far away, so its middle does not look flat) until it narrows into a crease; where no crease
    goes on, the corner is where the opening's edges meet (`_meeting_point`)."""
    from scipy.ndimage import gaussian_filter

    img = gaussian_filter(depth_image, 1.0)
    crease = hollowness(img, CREASE_REACH_M)
    wide = hollowness(img, max(0.7 * opening_m, CREASE_REACH_M)) if opening_m > 0 else None
    rows = img.shape[0]
    ends = []
    for step in (-1, 1):
        r, col, low, path = row, centre_col, 0, []
        hollow = crease if wide is None else wide
        edges, meeting = [], None
        while 0 <= col < img.shape[1]:
            if hollow is wide:
                # inside the opening: its middle, which rises or falls with the lips' line (the
                # deepest point inside need not)
                extent = _opening_extent(wide, r, col)
                if extent is not None:
                    r = sum(extent) // 2
                    edges.append((col, *extent))
                elif (ahead := _opening_ahead(wide, r, col, step)) is not None:
                    # teeth close behind the lips leave a stretch of the opening shallow (ICT's
                    # "E": its incisors, 2-3 mm behind the lips, from the midline out 7 mm):
                    # across it the opening goes on at its height
                    path.extend((r, c) for c in range(col, ahead[1], step))
                    r, col = ahead
                    continue
                else:
                    hollow = crease
                    meeting = _meeting_point(edges[-8:], col, step)
                    if meeting is not None:
                        r = min(max(meeting[0], 0), rows - 1)
                    path_at_switch = len(path)
            if hollow is crease:
                lo, hi = max(0, r - 1), min(rows, r + 2)
                r = lo + int(np.argmax(hollow[lo:hi, col]))
            path.append((r, col))
            floor = CREASE_MIN_M
            if wide is None and len(path) > CREASE_REFERENCE_COLUMNS:
                # a closed mouth's crease: it ends where it is much shallower than near the
                # midline (beyond the corner the cheek's fold goes on, shallow, out and down)
                if len(path) == CREASE_REFERENCE_COLUMNS + 1:
                    reference = float(np.median([crease[p] for p in path]))
                floor = max(CREASE_MIN_M, CREASE_FRACTION * reference)
            low = low + 1 if hollow[r, col] < floor else 0
            if low == 3:
                break
            col += step
        else:
            return None  # ran off the image: no end found
        if len(path) < 5:
            return None
        if meeting is not None and len(path) - path_at_switch < 5:
            # no crease beyond the opening: where its edges meet (kept on the image)
            ends.append(
                (
                    meeting[0] if 0 <= meeting[0] < rows else r,
                    min(max(meeting[1], 0), img.shape[1] - 1),
                )
            )
        else:
            ends.append(path[-4])
    return ends[0], ends[1]


def mouth_corners(
    points: Points,
    frame: ProfileFrame,
    v_line: float,
    opening_m: float = 0.0,
    half_width_m: float = 0.045,
) -> tuple[np.ndarray, np.ndarray] | None:
    """(point at -u, point at +u) (3,) each: the ends of the lips' line (`lip_line_ends`) on a
    point set, starting on the midline at height v_line (the middle of an opening `opening_m`
    tall, or the lips' meeting line); None where no end is found."""
    top, bottom = v_line + 0.02 + opening_m / 2, v_line - 0.025 - opening_m / 2
    img = front_depth_image(points, frame, half_width_m, top, bottom)
    if not np.isfinite(img).all():
        return None
    row = int((top - v_line) / PIXEL_M)
    ends = lip_line_ends(img, row, int(half_width_m / PIXEL_M), opening_m)
    if ends is None:
        return None
    return tuple(
        frame.origin
        + (c * PIXEL_M - half_width_m + PIXEL_M / 2) * frame.side
        + (top - (r + 0.5) * PIXEL_M) * frame.up
        + img[r, c] * frame.forward
        for r, c in ends
    )


def symmetry_offset(
    points: Points,
    frame: ProfileFrame,
    v_top: float,
    v_bottom: float,
    half_width_m: float = 0.03,
    search_m: float = 0.012,
) -> float:
    """How far along frame.side the face's symmetry plane lies from frame.origin: the shift
    (metres, within +- search_m, 0.5 mm steps) that makes the front depth image between
    heights v_top > v_bottom most alike to its mirror image (mean absolute difference over
    half_width_m either side), or 0 when that is within MIN_SYMMETRY_SHIFT_M.
    The start's nose tip puts the plane a few millimetres off on a turned head (6 mm at the
    lips on an ICT head turned 15 and tipped 10 degrees), and a midline profile that far off
    missed the lips' features."""
    wide = half_width_m + search_m
    img = front_depth_image(points, frame, wide, v_top, v_bottom)
    if not np.isfinite(img).all():
        return 0.0
    cols = img.shape[1]
    centre = cols // 2
    half = int(half_width_m / PIXEL_M)
    best, best_err = 0, np.inf
    for k in range(-int(search_m / PIXEL_M), int(search_m / PIXEL_M) + 1):
        c = centre + k
        left = img[:, c - half : c][:, ::-1]
        right = img[:, c + 1 : c + 1 + half]
        if left.shape != right.shape or left.shape[1] < half:
            continue
        err = float(np.mean(np.abs(left - right)))
        if err < best_err:
            best, best_err = k, err
    # within a millimetre is the face's own asymmetry and the image's pixel: the start stays
    return best * PIXEL_M if abs(best) * PIXEL_M > MIN_SYMMETRY_SHIFT_M else 0.0


# ------------------------------------------------------------------ landmarks for the fit

# Vertical lines through the lips, each named by its iBUG landmarks (outer upper, outer lower,
# inner upper, inner lower): the midline and one line either side through 50/58 and 52/56.
COLUMNS = ((51, 57, 62, 66), (50, 58, 61, 67), (52, 56, 63, 65))
# the features that pair a template vertex with a scan point on each line
SURFACE_FEATURES = ("subnasale", "upper_lip", "lower_lip", "sulcus", "chin")
# The outer lip landmarks (the vermilion borders) lie between a lip's bulge and the hollow
# beyond it, where no feature of the profile marks them: at the template's share of the way.
OUTER_BETWEEN = (("subnasale", "upper_lip"), ("lower_lip", "sulcus"))
MIN_CORNER_M = 0.008  # a mouth corner found nearer the midline than this is a failure
MIN_SYMMETRY_SHIFT_M = 0.001  # the symmetry plane moves from the start's only by more than this
INNER_SLACK_M = 0.002  # the inner lip off the midline: within this of the midline's span


@dataclass(frozen=True)
class TemplateFeatures:
    """The template's profile features on each of COLUMNS: `offset` (c,) its distance from the
    nose tip along the side axis; `vertex` [{feature: vertex id}] per column; `share`
    [{iBUG index: share of the way between the two features of OUTER_BETWEEN}] per column."""

    offset: tuple
    vertex: tuple
    share: tuple


def _column_frame(frame: ProfileFrame, offset: float) -> ProfileFrame:
    return ProfileFrame(frame.origin + offset * frame.side, frame.side, frame.up, frame.forward)


def _jump_bins(column: tuple) -> int:
    """How many bins' worth of JUMP_M a step across empty bins may take and stay one surface
    (`surface_runs`) on this line: one on the midline, where the incisors show through an open
    mouth a step behind the upper lip's edge (ICT's "E": 3.4 mm behind it, one empty bin
    between, and 62 went onto the teeth), two off it, where a rounded mouth's lips meet in a
    steep crease beyond the opening's corner (ICT's "ou": its walls 2.6 mm deep across one)."""
    return 1 if column == COLUMNS[0] else 2


def template_features(
    vertices: Points, faces: Faces, lm: np.ndarray, window_m: float
) -> TemplateFeatures:
    """The features `profile_features` finds on a template's sampled surface along each of
    COLUMNS, for a template in the house frame (+y up, +z toward the viewer) with iBUG landmark
    vertices `lm` (68,)."""
    nose = ProfileFrame(
        np.asarray(vertices[lm[30]], np.float64), np.eye(3)[0], np.eye(3)[1], np.eye(3)[2]
    )
    surface = surface_points(vertices, faces)
    offsets, vertex, share = [], [], []
    for column in COLUMNS:
        offset = float(np.mean([(vertices[lm[i]] - nose.origin) @ nose.side for i in column]))
        frame = _column_frame(nose, offset)
        predicted = predicted_heights(vertices, lm, frame)
        predicted.update(_column_predictions(vertices, lm, column, frame))
        found = profile_features(surface, frame, predicted, window_m, _jump_bins(column))
        height = {k: float((p - frame.origin) @ frame.up) for k, p in found.items()}
        shares = {}
        for i, (a, b) in zip(column[:2], OUTER_BETWEEN):
            if a in height and b in height and abs(height[b] - height[a]) > 1e-4:
                h = float((vertices[lm[i]] - frame.origin) @ frame.up)
                shares[i] = (h - height[a]) / (height[b] - height[a])
        offsets.append(offset)
        vertex.append(
            {
                name: int(np.argmin(np.linalg.norm(vertices - p, axis=1)))
                for name, p in found.items()
                if name in SURFACE_FEATURES
            }
        )
        share.append(shares)
    return TemplateFeatures(tuple(offsets), tuple(vertex), tuple(share))


def _column_predictions(
    vertices: Points, lm: np.ndarray, column: tuple, frame: ProfileFrame
) -> dict[str, float]:
    """The upper lip's height on a column where the column's own landmarks put it (off the
    midline, 51 and 62 would put it too high or low where the lips curve)."""
    h = [float((vertices[lm[i]] - frame.origin) @ frame.up) for i in column[::2]]
    return {"upper_lip": 0.5 * (h[0] + h[1])}


def scan_lip_landmarks(
    scan: Points,
    start: Points,
    lm: np.ndarray,
    features: TemplateFeatures,
    forward: np.ndarray,
    up: np.ndarray,
    window_m: float,
    stretch_columns: bool = False,
) -> tuple[np.ndarray, Points, dict[str, np.ndarray]]:
    """Landmarks for the fit from the scan's profiles along COLUMNS and the lips' line.

    scan (N, 3); start (n, 3) the fit's starting skin, aligned to the scan, with iBUG vertices
    `lm`; features the template's (`template_features`); forward, up the head's axes.
    Predictions are where `start` puts each feature. On each column the opening's edges (or the
    meeting line) give the inner lip's landmarks, the outer ones sit at the template's share of
    the way between the features about them (OUTER_BETWEEN), and each surface feature pulls the
    template vertex at the template's own. The mouth's corners (`found_corners`) are found
    after the midline; with `stretch_columns`, a side whose corner lies further out than the
    start's has its line read that much further out too (the lips stretch evenly between their
    corners: on ICT's "E" by 1.20-1.33 where its corners went 1.21). Not where the corners came
    in: a rounded mouth's lips push forward, and beside the midline they stay where they were
    (ICT's "oh": its corners in by 0.87, 50 and 58 by 0.97-1.03). Returns (vertex ids (k,),
    target points (k, 3), {name: (3,) point found}).
    """
    nose = ProfileFrame(np.asarray(start[lm[30]], np.float64), np.cross(up, forward), up, forward)
    heights = predicted_heights(start, lm, nose)
    nose = _column_frame(nose, symmetry_offset(scan, nose, heights["subnasale"], heights["chin"]))
    ids, pos, found = [], [], {}

    def pull(name, vid, point):
        found[name] = point
        ids.append(vid)
        pos.append(point)

    midline_heights = None
    corners = None
    stretch = (1.0, 1.0)  # each side's corner against the start's: set with `corners`
    from_lip_height = set()  # the midline's borders (0 upper, 1 lower) placed by the lip's
    # height from the opening's edge
    for k, column in enumerate(COLUMNS):
        offset = features.offset[k]
        if k > 0 and corners is not None and stretch_columns:
            on_right = offset * float((start[lm[48]] - nose.origin) @ nose.side) > 0
            offset *= max(stretch[0] if on_right else stretch[1], 1.0)
        frame = _column_frame(nose, offset)
        predicted = predicted_heights(start, lm, frame)
        predicted.update(_column_predictions(start, lm, column, frame))
        predicted.update(
            {name: float((start[i] - frame.origin) @ up) for name, i in features.vertex[k].items()}
        )
        v, depth, found_vd = read_profile(scan, frame, predicted, window_m, _jump_bins(column))
        height = {name: vd[0] for name, vd in found_vd.items()}
        if k == 0:
            midline_heights = height
            inner = [height[n] for n in ("opening_top", "opening_bottom", "stomion") if n in height]
            if not inner:
                break  # the midline found no lips: the side lines would guess
            inner_span = (max(inner) + INNER_SLACK_M, min(inner) - INNER_SLACK_M)
            inner_front = max(
                found_vd[n][1]
                for n in ("opening_top", "opening_bottom", "stomion")
                if n in found_vd
            )
        for name, vd in found_vd.items():
            if (
                k > 0
                and name in ("opening_top", "opening_bottom", "stomion")
                and not (
                    inner_span[1] <= vd[0] <= inner_span[0] and vd[1] <= inner_front + INNER_SLACK_M
                )
            ):
                # the lips' line off the midline stays near the midline's height, and the lips
                # curve back from the midline, not forward
                continue
            point = frame.from_profile(*vd)
            if name in features.vertex[k] and (k == 0 or name != "subnasale"):
                pull(f"{name}_{k}", features.vertex[k][name], point)
            elif name == "opening_top":
                pull(f"ibug_{column[2]}", lm[column[2]], point)
            elif name == "opening_bottom":
                pull(f"ibug_{column[3]}", lm[column[3]], point)
            elif name == "stomion":
                pull(f"ibug_{column[2]}", lm[column[2]], point)
                pull(f"ibug_{column[3]}", lm[column[3]], point)
        filled = fill_missing(v, drop_hidden(depth)) if height else None

        def on_profile(name: str, i: int, h: float) -> bool:
            """Pull iBUG i to the profile's surface at height h, if the profile reaches it."""
            if filled is None or not v[-1] <= h <= v[0]:
                return False
            pull(name, lm[i], frame.from_profile(h, float(np.interp(-h, -v, filled))))
            return True

        for i, (a, b), edge in zip(column[:2], OUTER_BETWEEN, ("opening_top", "opening_bottom")):
            if k > 0 and a == "subnasale":
                continue  # off the midline the hollow above the upper lip is the nostril's
            inner = column[2] if edge == "opening_top" else column[3]
            if i in features.share[k] and a in height and b in height:
                on_profile(
                    f"ibug_{i}", i, height[a] + features.share[k][i] * (height[b] - height[a])
                )
            elif edge in found_vd and f"ibug_{inner}" in found:  # (kept: near the midline's)
                # No bulge and hollow about the border (a lip rolled in, as FF's lower lip under
                # the upper teeth), but the opening's edge is this lip's inner edge: the border
                # lies the start's lip height from it. The lips' red keeps its height across
                # visemes (ICT's inner-to-outer lip 9.2-11.8 mm below, 9.3-10.8 above, but for
                # a pucker's 14), while the profile's lower lip on FF ran 17 mm down.
                lip_height = float((start[lm[i]] - start[lm[inner]]) @ up)
                if on_profile(f"ibug_{i}", i, height[edge] + lip_height) and k == 0:
                    from_lip_height.add(COLUMNS[0].index(i))
            elif k > 0 and column.index(i) in from_lip_height:
                # nothing on this line either: it moves as the midline's border moved
                m = COLUMNS[0][column.index(i)]
                on_profile(
                    f"ibug_{i}",
                    i,
                    float((start[lm[i]] - frame.origin) @ up)
                    + float((found[f"ibug_{m}"] - start[lm[m]]) @ up),
                )
        if k == 0:
            corners = found_corners(scan, nose, midline_heights)
            if corners is not None:
                right_is_minus = float((start[lm[48]] - nose.origin) @ nose.side) < 0
                right, left = corners if right_is_minus else corners[::-1]
                # each side's corner found over the start's, from the midline
                stretch = tuple(
                    float((c - nose.origin) @ nose.side)
                    / float((start[lm[i]] - nose.origin) @ nose.side)
                    for c, i in ((right, 48), (left, 54))
                )
    if corners is not None:
        pull("ibug_48", lm[48], right)
        pull("ibug_54", lm[54], left)
        # the inner corners keep their offset from the outer ones in the start
        pull("ibug_60", lm[60], right + start[lm[60]] - start[lm[48]])
        pull("ibug_64", lm[64], left + start[lm[64]] - start[lm[54]])
    return np.array(ids, np.int64), np.array(pos, np.float64).reshape(-1, 3), found


def found_corners(
    scan: Points, nose: ProfileFrame, height: dict[str, float]
) -> tuple[np.ndarray, np.ndarray] | None:
    """The mouth's corners on the scan (`mouth_corners`) from the lips' line or opening that the
    midline profile found (`height`: its features' heights), or None: none found, or one nearer
    the midline than MIN_CORNER_M or than half the other's distance (a failure, not a mouth)."""
    if "opening_top" in height and "opening_bottom" in height:
        opening = height["opening_top"] - height["opening_bottom"]
        corners = mouth_corners(
            scan,
            nose,
            0.5 * (height["opening_top"] + height["opening_bottom"]),
            opening if opening >= CREASE_OPENING_M else 0.0,
        )
    elif "stomion" in height:
        corners = mouth_corners(scan, nose, height["stomion"])
    else:
        corners = None
    if corners is not None:
        side = [float((c - nose.origin) @ nose.side) for c in corners]
        if min(abs(side[0]), abs(side[1])) >= max(MIN_CORNER_M, 0.5 * max(map(abs, side))):
            return corners
    return None
