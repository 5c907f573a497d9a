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

PROTRUSION_RADIUS_M = 0.035  # a nose tip stands out of what lies this near it
MIN_BEYOND = 0.05  # a scan with fewer of its points beyond reach is a face, taken whole: its
# few far points are the scan's own edge (ears, the neck's sides), not a bust's shoulders
TIP_CANDIDATES = 4000  # scan points tried as the nose tip (an even stride through the scan)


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
    scanner, from the median of the scan's points within PROTRUSION_RADIUS_M of it."""
    depth = scan @ view
    out = np.zeros(len(candidates))
    for k, neighbours in enumerate(tree.query_ball_point(scan[candidates], PROTRUSION_RADIUS_M)):
        out[k] = depth[candidates[k]] - np.median(depth[neighbours])
    return out


def find_face(scan: Points, scanner_m: np.ndarray, reach_m: float, tree=None) -> FaceRegion:
    """The face region of a scan taken from `scanner_m` (3,): the points within `reach_m` of
    the nose tip, the candidate standing out furthest toward the scanner (`protrusion`).

    scan : (N, 3) metres.  Returns a FaceRegion; on a scan of a face alone (fewer than
    MIN_BEYOND of its points beyond reach of its nose tip) `inside` is all True.
    """
    from scipy.spatial import cKDTree

    scan = np.asarray(scan, np.float64)
    tree = cKDTree(scan) if tree is None else tree
    centre = np.median(scan, axis=0)
    view = np.asarray(scanner_m, np.float64) - centre
    view /= np.linalg.norm(view)
    step = max(1, len(scan) // TIP_CANDIDATES)
    candidates = np.arange(0, len(scan), step)
    score = protrusion(scan, view, candidates, tree)
    best = candidates[np.argmax(score)]
    near_tip = tree.query_ball_point(scan[best], 0.005)  # the tip's own few millimetres
    tip = scan[near_tip].mean(axis=0)
    inside = np.linalg.norm(scan - tip, axis=1) <= reach_m
    if (~inside).mean() < MIN_BEYOND:
        inside[:] = True
    return FaceRegion(inside=inside, nose_tip=tip, reach_m=float(reach_m))
