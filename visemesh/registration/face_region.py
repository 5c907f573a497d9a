"""The face in a scan that holds more than a face: a bust's neck and shoulders, ears, hair.

A range scan of a head shows the face toward the scanner; the nose tip is the point that
stands furthest out of its surroundings along the view (a chest, a shoulder or the crown is
flat against its neighbours, a chin stands out less than the nose). The face region is then
the scan within reach of that tip: as far as the template's skin reaches from its own nose
tip, with a margin for bigger faces. The fit runs on that region, and it is what the fit is
judged on, so a neck or shoulders far from the template count neither for nor against it.

A scan from every side (a turntable's) has no one view: `face_view` looks from 64 directions
and takes the one from which the nose stands out most, and `seen_from_the_face` keeps what a
scanner there would see (the cleanup stage's step for such a scan).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline import InputError
from visemesh.formats import Points
from visemesh.geometry.sampling import SAMPLE_QUANTUM_M, position_sample
from visemesh.geometry.views import point_spacing, visible_from

PROTRUSION_RADIUS_M = 0.035  # a nose tip stands out of what lies this near it
MIN_BEYOND = 0.05  # a scan with fewer of its points beyond reach is a face, taken whole: its
# few far points are the scan's own edge (ears, the neck's sides), not a bust's shoulders
TIP_RADIUS_M = 0.01  # ... and nothing this near it stands further out (a tip, not a hollow)
MIN_NEIGHBOURS = 20  # points within PROTRUSION_RADIUS_M that a tip needs to be judged
FRONT_DEPTH_M = 0.05  # the nose tip lies no further than this behind the scan's front (its
# 99.5th percentile along the view): a chest may stand out as far, what is seen through a
# nostril or past an ear lies further behind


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


def protrusion(
    scan: Points,
    view: np.ndarray,
    candidates: np.ndarray,
    tree,
    spacing_m: float | None = None,
) -> np.ndarray:
    """(k,) metres: how far each candidate point stands out along `view` (3,) unit, toward the
    scanner, from the median of the scan's points within PROTRUSION_RADIUS_M of it; -inf for a
    candidate that is no tip: one with points in front of it close by (a stray point in a
    nostril or behind the lips), too few neighbours to judge (an outlier cleanup left), or too
    few within TIP_RADIUS_M for a surface there (`surface_points`, at the scan's `spacing_m`,
    measured unless given: the end of a spike of stray points off the hair stood out further
    than the nose and was taken for it)."""
    depth = scan @ view
    least = surface_points(point_spacing(scan, tree) if spacing_m is None else spacing_m)
    out = np.full(len(candidates), -np.inf)
    for k, neighbours in enumerate(tree.query_ball_point(scan[candidates], PROTRUSION_RADIUS_M)):
        if len(neighbours) < MIN_NEIGHBOURS:
            continue
        own = depth[candidates[k]]
        around = depth[neighbours]
        close = np.linalg.norm(scan[neighbours] - scan[candidates[k]], axis=1) < TIP_RADIUS_M
        if close.sum() < least or around[close].max() > own + TIP_RADIUS_M / 10:
            continue
        out[k] = own - np.median(around)
    return out


def surface_points(spacing_m: float) -> int:
    """The fewest points a surface puts within TIP_RADIUS_M of one of its points, at a median
    nearest-neighbour distance `spacing_m`: a quarter of a disc's worth at one point per
    (2 spacing)^2 (a spike's points lie along a line, a dozen or so)."""
    return int(0.25 * np.pi * (TIP_RADIUS_M / (2 * spacing_m)) ** 2)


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
    candidates = _foremost(scan[front], depth[front], front)
    score = protrusion(scan, view, candidates, tree)
    best = candidates[np.argmax(score)]
    # the tip is the foremost point near the best candidate, and the mean of its own few
    # millimetres (a single point carries the range noise)
    near = np.asarray(tree.query_ball_point(scan[best], TIP_RADIUS_M))
    apex = near[np.argmax(depth[near])]
    tip = scan[tree.query_ball_point(scan[apex], 0.003)].mean(axis=0)
    inside = np.linalg.norm(scan - tip, axis=1) <= reach_m
    if (~inside).mean() < MIN_BEYOND:
        inside[:] = True
    return FaceRegion(inside=inside, nose_tip=tip, reach_m=float(reach_m))


VIEW_DIRECTIONS = 64  # directions tried for a scan that surrounds its scanner (`face_view`)
VIEW_POINTS = 30000  # ... of the scan's points looked at for each
VIEW_DISTANCE_M = 0.5  # the scanner placed this far in front of the nose tip found
FACE_PATCH_M = 0.07  # the face about the tip whose facing direction the view takes
SEEN_DEPTH_M = 0.005  # `seen_from_the_face`: a point this far behind another is out of sight


def face_view(scan: Points) -> tuple[np.ndarray, dict]:
    """Where a scanner in front of the face would stand, for a scan taken from every side (a
    turntable's, or one walked around the head): from each of VIEW_DIRECTIONS directions
    evenly over the sphere, the points seen from there and the one among them standing out
    furthest toward it (`protrusion`); the nose is the point that stands out most of all.
    Returns (the position (3,) VIEW_DISTANCE_M in front of that tip, a report)."""
    from scipy.spatial import cKDTree

    scan = np.asarray(scan, np.float64)
    sample = scan[position_sample(scan, VIEW_POINTS, SAMPLE_QUANTUM_M)]
    spacing = point_spacing(sample)
    centre = (sample.min(axis=0) + sample.max(axis=0)) / 2
    far = float(np.linalg.norm(np.ptp(sample, axis=0))) + VIEW_DISTANCE_M
    best = (-np.inf, None, None)
    for view in _sphere_directions(VIEW_DIRECTIONS):
        # what a scanner there would see, as a one-view scan shows it: the underside of a chin
        # is not among a chin's neighbours, where it made the chin stand out like a nose
        seen = sample[visible_from(sample, centre + far * view, spacing_m=spacing)]
        depth = seen @ view
        front = np.flatnonzero(depth >= np.percentile(depth, 99.5) - FRONT_DEPTH_M)
        candidates = _foremost(seen[front], depth[front], front)
        score = protrusion(seen, view, candidates, cKDTree(seen), spacing)
        if len(score) and score.max() > best[0]:
            best = (float(score.max()), view, seen[candidates[np.argmax(score)]])
    score, view, tip = best
    if view is None:
        raise InputError(
            "the scan surrounds its scanner position and no nose stands out of it from any "
            "side; set [capture] scanner_position_m to a point in front of the face"
        )
    # The nearest of the directions tried can lie 15 degrees off the face's front, and the
    # fit's start tries tilts of 10 and 20 degrees only: the view is turned to face the face
    # (the least-spread axis of what is seen within FACE_PATCH_M of the tip).
    seen = sample[visible_from(sample, tip + far * view, spacing_m=spacing)]
    patch = seen[np.linalg.norm(seen - tip, axis=1) < FACE_PATCH_M]
    axis = np.linalg.svd(patch - patch.mean(axis=0), full_matrices=False)[2][2]
    view = axis if axis @ view > 0 else -axis
    position = tip + VIEW_DISTANCE_M * view
    return position, {
        "surrounding": True,
        "nose_tip_m": [round(float(c), 5) for c in tip],
        "standing_out_m": round(score, 5),
        "position_m": [round(float(c), 5) for c in position],
    }


def seen_from_the_face(scan: Points) -> tuple[np.ndarray, np.ndarray, dict]:
    """A scan from every side as a scanner in front of its face (`face_view`) would have seen
    it: (which points (N,) bool, the position (3,), the report with `points_seen`). Points
    further than SEEN_DEPTH_M behind the nearest in their direction are left out: at 20 mm
    the sides of the nose and the ears kept points of the surfaces behind them and the fit's
    face mean rose from 1.1 to 1.6 mm."""
    position, found = face_view(scan)
    seen = visible_from(scan, position, depth_m=SEEN_DEPTH_M)
    found["points_seen"] = int(seen.sum())
    return seen, position, found


def _foremost(points: Points, depth: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """The ids of the points that stand furthest forward (largest `depth`) of every point within
    TIP_RADIUS_M of them: the tips of the nose, the chin, the brows. A sparse sample of the
    front missed the nose's few millimetres of tip where a chin's broad bump was always hit."""
    from scipy.spatial import cKDTree

    # (the 16 nearest within the radius: on a dense scan a smaller radius, more candidates)
    _, near = cKDTree(points).query(points, k=16, distance_upper_bound=TIP_RADIUS_M)
    ahead = depth >= np.r_[depth, -np.inf][near].max(axis=1)
    return ids[ahead]


def _sphere_directions(count: int) -> np.ndarray:
    """(count, 3) unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    phi = np.pi * (1.0 + 5**0.5) * i
    r = np.sqrt(1.0 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
