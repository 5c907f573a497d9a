"""The face in a scan that holds more than a face: a bust's neck and shoulders, ears, hair.

A range scan of a head shows the face toward the scanner; the nose tip is the point that
stands furthest out of its surroundings along the view (a chest, a shoulder or the crown is
flat against its neighbours, a chin stands out less than the nose). The face region is then
the scan within reach of that tip: as far as the template's skin reaches from its own nose
tip, with a margin for bigger faces. The fit runs on that region, and it is what the fit is
judged on, so a neck or shoulders far from the template count neither for nor against it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from visemesh.formats import Points
from visemesh.geometry.cloud import SAMPLE_QUANTUM_M, position_sample

PROTRUSION_RADIUS_M = 0.035  # a nose tip stands out of what lies this near it
MIN_BEYOND = 0.05  # a scan with fewer of its points beyond reach is a face, taken whole: its
# few far points are the scan's own edge (ears, the neck's sides), not a bust's shoulders
TIP_RADIUS_M = 0.01  # ... and nothing this near it stands further out (a tip, not a hollow)
MIN_NEIGHBOURS = 20  # points within PROTRUSION_RADIUS_M that a tip needs to be judged
FRONT_DEPTH_M = 0.05  # the nose tip lies no further than this behind the scan's front (its
# 99.5th percentile along the view): a chest may stand out as far, what is seen through a
# nostril or past an ear lies further behind
TIP_CANDIDATES = 4000  # scan points tried as the nose tip (`position_sample`)


@dataclass(frozen=True)
class FaceRegion:
    """inside (N,) bool over the scan's points; nose_tip (3,) metres; reach_m the radius."""

    inside: np.ndarray
    nose_tip: np.ndarray
    reach_m: float

    def within(self, points: Points, reach_m: float) -> np.ndarray:
        """(k,) bool: which of `points` (k, 3) lie within `reach_m` of the nose tip."""
        return np.linalg.norm(np.asarray(points) - self.nose_tip, axis=1) <= reach_m

    def report(self) -> dict:
        return {
            "points": int(self.inside.sum()),
            "of": int(len(self.inside)),
            "nose_tip_m": [round(float(x), 5) for x in self.nose_tip],
            "reach_m": round(float(self.reach_m), 4),
        }


def protrusion(scan: Points, view: np.ndarray, candidates: np.ndarray, tree) -> np.ndarray:
    """(k,) metres: how far each candidate point stands out along `view` (3,) unit, toward the
    scanner, from the median of the scan's points within PROTRUSION_RADIUS_M of it; -inf for a
    candidate that is no tip: one with points in front of it close by (a stray point in a
    nostril or behind the lips), or too few neighbours to judge (an outlier cleanup left)."""
    depth = scan @ view
    out = np.full(len(candidates), -np.inf)
    for k, neighbours in enumerate(tree.query_ball_point(scan[candidates], PROTRUSION_RADIUS_M)):
        if len(neighbours) < MIN_NEIGHBOURS:
            continue
        own = depth[candidates[k]]
        around = depth[neighbours]
        close = np.linalg.norm(scan[neighbours] - scan[candidates[k]], axis=1) < TIP_RADIUS_M
        if around[close].max() > own + TIP_RADIUS_M / 10:
            continue
        out[k] = own - np.median(around)
    return out


def find_face(scan: Points, scanner_m: np.ndarray, reach_m: float) -> FaceRegion:
    """The face region of a scan taken from `scanner_m` (3,): the points within `reach_m` of
    the nose tip, the candidate standing out furthest toward the scanner (`protrusion`).

    scan : (N, 3) metres.  Returns a FaceRegion; on a scan of a face alone (fewer than
    MIN_BEYOND of its points beyond reach of its nose tip) `inside` is all True.
    """
    from scipy.spatial import cKDTree

    scan = np.asarray(scan, np.float64)
    tree = cKDTree(scan)
    centre = np.median(scan, axis=0)
    view = np.asarray(scanner_m, np.float64) - centre
    view /= np.linalg.norm(view)
    depth = scan @ view
    front = np.flatnonzero(depth >= np.percentile(depth, 99.5) - FRONT_DEPTH_M)
    candidates = front[position_sample(scan[front], TIP_CANDIDATES, SAMPLE_QUANTUM_M)]
    score = protrusion(scan, view, candidates, tree)
    best = candidates[np.argmax(score)]
    # the candidates are a sample: the tip is the foremost point near the best of them, and
    # the mean of its own few millimetres (a single point carries the range noise)
    near = np.asarray(tree.query_ball_point(scan[best], TIP_RADIUS_M))
    apex = near[np.argmax(depth[near])]
    tip = scan[tree.query_ball_point(scan[apex], 0.003)].mean(axis=0)
    inside = np.linalg.norm(scan - tip, axis=1) <= reach_m
    if (~inside).mean() < MIN_BEYOND:
        inside[:] = True
    return FaceRegion(inside=inside, nose_tip=tip, reach_m=float(reach_m))
