"""Profiles of a face: the front-most surface in a thin vertical band, seen side-on.

`ProfileFrame` is the frame a profile is read in: an origin on the band's plane (the nose tip
on the symmetry plane, or a column beside it) and the head's side, up and forward axes, which
the caller gives (it computes no axes of its own). `midline_profile` samples the band,
`drop_hidden` and `surface_runs` clean it, and `find_features` finds its bulges and hollows
(subnasale, lips, opening or meeting line, sulcus, chin) near their predicted heights
(`predicted_heights`); `profile_features` does all of it for one frame. `surface_points`
samples a template's surface so that the same detector reads it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from visemesh.formats import Faces, Points

BAND_HALF_WIDTH_M = 0.0025  # the profile's band about the symmetry plane
BIN_M = 0.0005  # profile sampling along the head's up axis
GAP_BEHIND_M = 0.003  # a bin this far behind the front on both sides saw no front
JUMP_M = 0.0025  # a step this deep between neighbouring bins leaves the surface
MIN_PROMINENCE_M = 0.00015  # a bulge or hollow less marked than this is not a feature


@dataclass(frozen=True)
class ProfileFrame:
    """Where a profile is read: `origin` (3,) on its plane, unit axes side, up, forward."""

    origin: np.ndarray
    side: np.ndarray
    up: np.ndarray
    forward: np.ndarray

    def to_profile(self, points: Points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q = np.asarray(points, np.float64) - self.origin
        return q @ self.side, q @ self.up, q @ self.forward

    def from_profile(self, v: float, depth: float) -> np.ndarray:
        return self.origin + v * self.up + depth * self.forward


def midline_profile(
    points: Points, frame: ProfileFrame, v_top: float, v_bottom: float
) -> tuple[np.ndarray, np.ndarray]:
    """(v (m,), depth (m,)): the front-most depth of the points within BAND_HALF_WIDTH_M of the
    symmetry plane, per BIN_M of height from v_top down to v_bottom (NaN where no point)."""
    u, v, d = frame.to_profile(points)
    keep = (np.abs(u) < BAND_HALF_WIDTH_M) & (v <= v_top) & (v >= v_bottom)
    edges = np.arange(v_top, v_bottom - BIN_M, -BIN_M)
    centres = edges[:-1] - BIN_M / 2
    b = np.clip(((v_top - v[keep]) / BIN_M).astype(np.int64), 0, len(centres) - 1)
    # the front-most point: the band also holds surfaces behind the face's (the mouth's inside
    # seen through a gap between samples, the far side of a fold)
    depth = np.full(len(centres), -np.inf)
    np.maximum.at(depth, b, d[keep])
    depth[~np.isfinite(depth)] = np.nan
    return centres, depth


def drop_hidden(depth: np.ndarray, reach_bins: int = 2) -> np.ndarray:
    """depth with NaN in the bins that caught no front point: more than GAP_BEHIND_M behind
    the front on both sides within `reach_bins` (a real opening is taller than that: inside it,
    one side at least is opening too); and in a bin that stands out alone, more than JUMP_M
    (the step that ends a surface, `surface_runs`) in front of the next bins with a point on
    both sides (within `reach_bins`): an outlier the cleanup left (no face has a spike that
    narrow). One on ICT's FF (other noise draws), 2.7-3.7 mm in front of its upper lip, cut the
    lip in two: an "opening" 3-4 mm above the lips' own, and 66 17 mm off."""
    n = len(depth)
    pad = np.pad(depth, reach_bins, constant_values=np.nan)
    above = np.full(n, -np.inf)
    below = np.full(n, -np.inf)
    for k in range(1, reach_bins + 1):
        above = np.fmax(above, pad[reach_bins - k : reach_bins - k + n])
        below = np.fmax(below, pad[reach_bins + k : reach_bins + k + n])
    out = depth.copy()
    out[(above - depth > GAP_BEHIND_M) & (below - depth > GAP_BEHIND_M)] = np.nan
    # then the spikes, among what is left (beside what lies behind, the surface stands out)
    ok = np.flatnonzero(np.isfinite(out))
    if len(ok) >= 3:
        d, near = out[ok], np.diff(ok) <= reach_bins
        alone = (d[1:-1] - d[:-2] > JUMP_M) & (d[1:-1] - d[2:] > JUMP_M) & near[:-1] & near[1:]
        out[ok[1:-1][alone]] = np.nan
    return out


def fill_missing(v: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """depth (m,) with its NaN bins filled by linear interpolation along v (m,) (downward)."""
    ok = np.isfinite(depth)
    # v runs downward (decreasing): np.interp wants increasing x
    return np.interp(-v, -v[ok], depth[ok])


def _smooth(x: np.ndarray, sigma_bins: float = 2.0) -> np.ndarray:
    k = np.arange(-3 * int(sigma_bins), 3 * int(sigma_bins) + 1)
    g = np.exp(-0.5 * (k / sigma_bins) ** 2)
    return np.convolve(np.pad(x, len(k) // 2, mode="edge"), g / g.sum(), mode="valid")


def _extremum(v, d, sign, v_hi, v_lo, line=None):
    """Index of the bulge (sign +1) or hollow (-1) of d within heights [v_lo, v_hi]: the
    extremum after removing a linear trend (`line` (v0, d0, v1, d1), else the window's own
    fit); None when it falls on the window's edge or stands out less than MIN_PROMINENCE_M."""
    sel = np.flatnonzero((v <= v_hi) & (v >= v_lo))
    if len(sel) < 5:
        return None
    vs, ds = v[sel], d[sel]
    if line is None:
        trend = np.polyval(np.polyfit(vs, ds, 1), vs)
    else:
        v0, d0, v1, d1 = line
        trend = d0 + (d1 - d0) * (vs - v0) / (v1 - v0)
    i = int(np.argmax(sign * (ds - trend)))
    if i in (0, len(vs) - 1) or sign * (ds[i] - trend[i]) < MIN_PROMINENCE_M:
        return None
    return int(sel[i])


def surface_runs(
    depth: np.ndarray, max_missing: int = 3, jump_bins: int = 2
) -> list[tuple[int, int]]:
    """[(first bin, last bin)] of the profile's pieces of continuous surface, top to bottom: a
    piece ends at a step deeper than JUMP_M per bin between valid bins (jump_bins JUMP_M at
    most, `_jump_bins`) or after more than max_missing empty bins in a row (the mouth's
    opening, a part the scanner could not see)."""
    ok = np.flatnonzero(np.isfinite(depth))
    if len(ok) == 0:
        return []
    gap = np.diff(ok)
    step = np.abs(np.diff(depth[ok]))
    # The allowed step grows with the empty bins between (a steep slope sampled sparsely), but
    # not past jump_bins bins' worth: the demo's aa, thinned to ~1 mm, had its upper lip's edge
    # and the incisors 7.5 mm behind it four bins apart, one "surface" that put 62 on the teeth.
    cut = np.flatnonzero((gap > max_missing + 1) | (step > JUMP_M * np.minimum(gap, jump_bins)))
    starts = np.r_[ok[0], ok[cut + 1]]
    ends = np.r_[ok[cut], ok[-1]]
    return list(zip(starts.tolist(), ends.tolist()))


def find_features(
    v: np.ndarray,
    depth: np.ndarray,
    predicted: dict[str, float],
    window_m: float,
    jump_bins: int = 2,
) -> dict[str, tuple[float, float]]:
    """{feature: (v, depth)} down the midline profile (v (m,) heights, decreasing; depth (m,)
    toward the viewer, NaN where empty), near the predicted heights.

    The upper lip is the bulge within predicted +- window_m, the subnasale the hollow above it.
    The profile is cut into pieces of continuous surface (`surface_runs`). Below the upper lip's
    piece, the longest is the lower face's; pieces right above it that are not behind the line
    from the upper lip's end to it are its too (a lower lip whose underside the scanner did not
    see), and the rest between are the mouth's inside (teeth, tongue). Then the mouth is open:
    the upper piece's last bin and the lower lip's piece's first are the opening's edges (iBUG
    62 and 66 on the midline). When the upper lip's piece runs on, the mouth is closed and the
    stomion is the crease (a hollow) within a window below the upper lip. The lower lip is the bulge below the opening or stomion (against its window's
    trend), the chin the bulge below it and the sulcus the hollow between them (against the
    line joining the ends of their search).
    """
    d = drop_hidden(depth)
    if np.isfinite(d).sum() < 10:
        return {}
    filled = _smooth(fill_missing(v, d))
    out: dict[str, tuple[float, float]] = {}

    def keep(name, i):
        if i is not None:
            out[name] = (float(v[i]), float(d[i] if name.startswith("opening") else filled[i]))
        return i

    c = predicted["upper_lip"]
    ul = keep("upper_lip", _extremum(v, filled, 1, c + window_m, c - window_m))
    if ul is None:
        return out
    keep("subnasale", _extremum(v, filled, -1, predicted["subnasale"] + window_m, v[ul]))
    runs = surface_runs(d, jump_bins=jump_bins)
    if not runs:
        return out
    # the upper lip's piece (its bulge may sit in an empty bin the smoothing filled)
    k = int(np.argmin([0 if a <= ul <= b else min(abs(ul - a), abs(ul - b)) for a, b in runs]))
    below = [r for r in runs[k + 1 :] if v[r[0]] > v[runs[k][1]] - 4 * window_m]
    lower = None
    if below:
        # the lower face: the longest piece; the pieces right above it that are not behind the
        # line from the upper lip's end to it belong to it too (a lower lip whose underside the
        # scanner did not see); teeth, tongue and the mouth's back lie behind that line
        lower = int(np.argmax([b - a for a, b in below]))
        v0, d0 = v[runs[k][1]], d[runs[k][1]]
        v1, d1 = v[below[lower][0]], d[below[lower][0]]
        while lower > 0:
            a, b = below[lower - 1]
            seg = np.flatnonzero(np.isfinite(d[a : b + 1])) + a
            line = d0 + (d1 - d0) * (v[seg] - v0) / (v1 - v0)
            if np.median(d[seg] - line) < -JUMP_M:
                break
            lower -= 1
    # an upper lip's surface that runs on far below its bulge went over a closed mouth (lips
    # pressed, or the lower lip tucked under the upper teeth) and broke somewhere else
    if lower is not None and v[runs[k][1]] > v[ul] - 1.5 * window_m:
        keep("opening_top", runs[k][1])
        edge = keep("opening_bottom", below[lower][0])
    else:
        edge = keep("stomion", _extremum(v, filled, -1, v[ul] - BIN_M * 2, v[ul] - window_m * 1.5))
    if edge is None:
        return out
    low = np.flatnonzero(np.isfinite(d))[-1]
    ll = keep("lower_lip", _extremum(v, filled, 1, v[edge] - BIN_M, v[edge] - 1.5 * window_m))
    if ll is None:
        return out
    chin = keep(
        "chin",
        _extremum(v, filled, 1, v[ll] - window_m, v[low], (v[ll], filled[ll], v[low], filled[low])),
    )
    if chin is not None:
        keep("sulcus", _extremum(v, filled, -1, v[ll], v[chin]))
    return out


def surface_points(vertices: Points, faces: Faces, per_m2: float = 4e6, seed: int = 0) -> Points:
    """Area-uniform samples of a mesh (`per_m2` per square metre, seeded): the template seen as
    a scan, so that one detector serves both."""
    tri = np.asarray(vertices, np.float64)[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    n = int(min(max(area.sum() * per_m2, 1000), 400000))
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(faces), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    return (tri[pick] * bary[:, :, None]).sum(1)


def predicted_heights(vertices: Points, lm: np.ndarray, frame: ProfileFrame) -> dict[str, float]:
    """Where iBUG landmarks (vertex ids `lm` of `vertices`) put the features the search starts
    from, as heights along frame.up: the subnasale at 33, the upper lip halfway between its
    outer and inner midpoints (51, 62), the chin three quarters of the way from 57 to 8."""
    h = {i: float((vertices[lm[i]] - frame.origin) @ frame.up) for i in (33, 51, 57, 62, 8)}
    return {
        "subnasale": h[33],
        "upper_lip": 0.5 * (h[51] + h[62]),
        "chin": h[57] + 0.75 * (h[8] - h[57]),
    }


def read_profile(
    points: Points,
    frame: ProfileFrame,
    predicted: dict[str, float],
    window_m: float,
    jump_bins: int = 2,
):
    """(v, depth, {feature: (v, depth)}): the midline profile of `frame` from above the
    predicted subnasale to below the chin, and the features `find_features` finds on it."""
    top = predicted["subnasale"] + 2 * window_m
    bottom = predicted["chin"] - 4 * window_m
    v, depth = midline_profile(points, frame, top, bottom)
    return v, depth, find_features(v, depth, predicted, window_m, jump_bins)


def profile_features(
    points: Points,
    frame: ProfileFrame,
    predicted: dict[str, float],
    window_m: float,
    jump_bins: int = 2,
) -> dict[str, np.ndarray]:
    """{feature: (3,) point} found on a point set's midline profile (`find_features`)."""
    return {
        k: frame.from_profile(*vd)
        for k, vd in read_profile(points, frame, predicted, window_m, jump_bins)[2].items()
    }


# --------------------------------------------------------------------------- the mouth's corners
