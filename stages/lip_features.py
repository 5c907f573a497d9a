"""Lip features found on a scan's geometry: landmarks for a fit that was given none.

A surface distance cannot tell lips that slid along the face from lips in the right place, so a
fit with no landmarks needs correspondences from somewhere. The face's midline profile (the
front-most scan points in a thin band about the head's symmetry plane, seen side-on) carries
them: below the nose it runs through the subnasale (a hollow), the upper lip (a bulge), the
lips' meeting line or the mouth's opening, the lower lip (a bulge), the mentolabial sulcus (a
hollow) and the chin (a bulge). The same detector runs on the template's surface and on the
scan, and each feature found on both becomes a landmark: the template vertex at the template's
feature is pulled to the scan's. Where the mouth is open, the opening's top and bottom edges on
the midline are the inner-lip midpoints (iBUG 62 and 66); where it is closed, both sit on the
meeting line.

Each feature is searched near where the current start puts it (within `window_m`), as the
extremum of the profile after removing the window's linear trend, so that a head pitched
differently from the template does not move it. Features are kept in order down the face.

Pure functions only; `fit` calls `scan_lip_landmarks`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .formats import Faces, Points

# (name, +1 for a bulge (a maximum of the depth toward the viewer), -1 for a hollow)
FEATURES = (("subnasale", -1), ("upper_lip", 1), ("stomion", -1), ("lower_lip", 1),
            ("sulcus", -1), ("chin", 1))
BAND_HALF_WIDTH_M = 0.0025   # the profile's band about the symmetry plane
BIN_M = 0.0005               # profile sampling along the head's up axis
GAP_BEHIND_M = 0.003         # a bin this far behind the front on both sides saw no front
JUMP_M = 0.0025              # a step this deep between neighbouring bins leaves the surface


@dataclass(frozen=True)
class HeadFrame:
    """Where the head is: `origin` (3,) on the symmetry plane, unit axes side, up, forward."""

    origin: np.ndarray
    side: np.ndarray
    up: np.ndarray
    forward: np.ndarray

    def to_profile(self, points: Points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q = np.asarray(points, np.float64) - self.origin
        return q @ self.side, q @ self.up, q @ self.forward

    def from_profile(self, v: float, depth: float) -> np.ndarray:
        return self.origin + v * self.up + depth * self.forward


def midline_profile(points: Points, frame: HeadFrame, v_top: float, v_bottom: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(v (m,), depth (m,)): the front-most depth of the points within BAND_HALF_WIDTH_M of the
    symmetry plane, per BIN_M of height from v_top down to v_bottom (NaN where no point)."""
    u, v, d = frame.to_profile(points)
    keep = (np.abs(u) < BAND_HALF_WIDTH_M) & (v <= v_top) & (v >= v_bottom)
    edges = np.arange(v_top, v_bottom - BIN_M, -BIN_M)
    centres = edges[:-1] - BIN_M / 2
    depth = np.full(len(centres), np.nan)
    b = np.clip(((v_top - v[keep]) / BIN_M).astype(np.int64), 0, len(centres) - 1)
    order = np.argsort(b, kind="stable")
    b, dk = b[order], d[keep][order]
    starts = np.r_[0, np.flatnonzero(np.diff(b)) + 1]
    for s, e in zip(starts, np.r_[starts[1:], len(b)]):
        # the front-most point: the band also holds surfaces behind the face's (the mouth's
        # inside seen through a gap between samples, the far side of a fold)
        depth[b[s]] = float(dk[s:e].max())
    return centres, depth


def drop_hidden(depth: np.ndarray, reach_bins: int = 2) -> np.ndarray:
    """depth with NaN in the bins that caught no front point: more than GAP_BEHIND_M behind
    the front on both sides within `reach_bins` (a real opening is taller than that: inside it,
    one side at least is opening too)."""
    n = len(depth)
    pad = np.pad(depth, reach_bins, constant_values=np.nan)
    above = np.full(n, -np.inf)
    below = np.full(n, -np.inf)
    for k in range(1, reach_bins + 1):
        above = np.fmax(above, pad[reach_bins - k: reach_bins - k + n])
        below = np.fmax(below, pad[reach_bins + k: reach_bins + k + n])
    out = depth.copy()
    out[(above - depth > GAP_BEHIND_M) & (below - depth > GAP_BEHIND_M)] = np.nan
    return out


def _fill(v: np.ndarray, depth: np.ndarray) -> np.ndarray:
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
    fit); None when it falls on the window's edge."""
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
    return None if i in (0, len(vs) - 1) else int(sel[i])


def surface_runs(depth: np.ndarray, max_missing: int = 3) -> list[tuple[int, int]]:
    """[(first bin, last bin)] of the profile's pieces of continuous surface, top to bottom: a
    piece ends at a step deeper than JUMP_M per bin between valid bins or after more than
    max_missing empty bins in a row (the mouth's opening, a part the scanner could not see)."""
    ok = np.flatnonzero(np.isfinite(depth))
    if len(ok) == 0:
        return []
    gap = np.diff(ok)
    step = np.abs(np.diff(depth[ok]))
    cut = np.flatnonzero((gap > max_missing + 1) | (step > JUMP_M * gap))
    starts = np.r_[ok[0], ok[cut + 1]]
    ends = np.r_[ok[cut], ok[-1]]
    return list(zip(starts.tolist(), ends.tolist()))


def find_features(v: np.ndarray, depth: np.ndarray, predicted: dict[str, float],
                  window_m: float) -> dict[str, tuple[float, float]]:
    """{feature: (v, depth)} down the midline profile (v (m,) heights, decreasing; depth (m,)
    toward the viewer, NaN where empty), near the predicted heights.

    The upper lip is the bulge within predicted +- window_m, the subnasale the hollow above it.
    The profile is cut into pieces of continuous surface (`surface_runs`). Below the upper lip's
    piece, a piece that a later one starts in front of is the mouth's inside (teeth, tongue:
    going down, the lower lip comes forward again) and is skipped; the first piece that is not
    is the lower lip's, and the mouth is open: the upper piece's last bin and the lower piece's
    first are the opening's edges (iBUG 62 and 66 on the midline). When the upper lip's piece
    runs on, the mouth is closed and the stomion is the crease (a hollow) within a window below
    the upper lip. The lower lip is the bulge below the opening or stomion (against its window's
    trend), the chin the bulge below it and the sulcus the hollow between them (against the
    line joining the ends of their search).
    """
    d = drop_hidden(depth)
    if np.isfinite(d).sum() < 10:
        return {}
    filled = _smooth(_fill(v, d))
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
    runs = surface_runs(d)
    k = next(i for i, (a, b) in enumerate(runs) if a <= ul <= b)
    below = [r for r in runs[k + 1:] if v[r[0]] > v[runs[k][1]] - 3 * window_m]
    lower = next((j for j, r in enumerate(below)
                  if not any(d[s[0]] - d[r[1]] > JUMP_M for s in below[j + 1:])), None)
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
    chin = keep("chin", _extremum(v, filled, 1, v[ll] - window_m, v[low],
                                  (v[ll], filled[ll], v[low], filled[low])))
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


def predicted_heights(vertices: Points, lm: np.ndarray, frame: HeadFrame) -> dict[str, float]:
    """Where the template's iBUG landmarks put each feature, as heights along frame.up:
    the subnasale at 33, the lips halfway between their outer and inner midpoints, the
    stomion between 62 and 66, the sulcus and chin between 57 and 8."""
    h = {i: float((vertices[lm[i]] - frame.origin) @ frame.up) for i in (33, 51, 57, 62, 66, 8)}
    return {"subnasale": h[33], "upper_lip": 0.5 * (h[51] + h[62]),
            "stomion": 0.5 * (h[62] + h[66]), "lower_lip": 0.5 * (h[66] + h[57]),
            "sulcus": h[57] + 0.4 * (h[8] - h[57]), "chin": h[57] + 0.75 * (h[8] - h[57])}


def profile_features(points: Points, frame: HeadFrame, predicted: dict[str, float],
                     window_m: float) -> dict[str, np.ndarray]:
    """{feature: (3,) point} found on a point set's midline profile (`find_features`)."""
    top = predicted["subnasale"] + 2 * window_m
    bottom = predicted["chin"] - 4 * window_m
    v, depth = midline_profile(points, frame, top, bottom)
    return {k: frame.from_profile(*vd) for k, vd in find_features(v, depth, predicted,
                                                                  window_m).items()}


# the features that pair a template vertex with a scan point; the inner lip pairs with iBUG
SURFACE_FEATURES = ("subnasale", "upper_lip", "lower_lip", "sulcus", "chin")
INNER_LIP = {"opening_top": (62,), "opening_bottom": (66,), "stomion": (62, 66)}


def template_features(vertices: Points, faces: Faces, lm: np.ndarray, window_m: float
                      ) -> dict[str, int]:
    """{feature: vertex id} on a template whose frame is the house one (+y up, +z toward the
    viewer) with iBUG landmark vertices `lm` (68,): the vertex nearest to each feature that
    `profile_features` finds on its sampled surface."""
    frame = HeadFrame(np.asarray(vertices[lm[30]], np.float64), np.eye(3)[0], np.eye(3)[1],
                      np.eye(3)[2])
    found = profile_features(surface_points(vertices, faces), frame,
                             predicted_heights(vertices, lm, frame), window_m)
    return {name: int(np.argmin(np.linalg.norm(vertices - p, axis=1)))
            for name, p in found.items() if name in SURFACE_FEATURES}


def scan_lip_landmarks(scan: Points, start: Points, lm: np.ndarray, features: dict[str, int],
                       forward: np.ndarray, up: np.ndarray, window_m: float
                       ) -> tuple[np.ndarray, Points, dict[str, np.ndarray]]:
    """Landmarks for the fit from the scan's midline profile.

    scan (N, 3); start (n, 3) the fit's starting skin, aligned to the scan, with iBUG vertices
    `lm`; features the template's {feature: vertex id} (`template_features`); forward, up the
    head's axes. Predictions are where `start` puts each feature. Returns (vertex ids (k,),
    target points (k, 3), {feature: (3,) point found}).
    """
    frame = HeadFrame(np.asarray(start[lm[30]], np.float64), np.cross(up, forward), up, forward)
    predicted = predicted_heights(start, lm, frame)
    predicted.update({name: float((start[i] - frame.origin) @ up) for name, i in features.items()})
    found = profile_features(scan, frame, predicted, window_m)
    ids, pos = [], []
    for name, p in found.items():
        targets = [features[name]] if name in features else [lm[i] for i in INNER_LIP.get(name, ())]
        for vid in targets:
            ids.append(vid)
            pos.append(p)
    return np.array(ids, np.int64), np.array(pos, np.float64).reshape(-1, 3), found

