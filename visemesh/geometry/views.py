"""Where a scan is seen from: which of its points a scanner at a position would see, and whether
the scan surrounds that position or was taken from more than one side.

A range finder or a depth camera gives what one view sees. A turntable or a handheld scanner
walked around the head gives a closed surface: exported about its own centre, its "scanner
position" (the origin) lies inside it, and from any one position outside, the back of the head
hides behind the face. Such a scan is `surrounding`; the cleanup stage then looks for the face
(`visemesh.registration.face_region.face_view`) and keeps what a scanner in front of it sees.
"""

from __future__ import annotations

import numpy as np

from visemesh.formats import Points
from visemesh.geometry.sampling import SAMPLE_QUANTUM_M, position_sample

# The directions from a position to a one-view scan's points lie within a cone (their mean's
# length near 1: 0.9 and more for a face or bust seen from 0.5 m); around a closed head they
# cancel out.
SURROUND_SPREAD = 0.4
# A one-view scan hides nothing from its own scanner; from outside a closed head about half of
# it lies behind the other half.
HIDDEN_SHARE = 0.2
HIDDEN_DEPTH_M = 0.02  # further than this behind the nearest point on its ray: out of sight


def _ray_frame(dirs: np.ndarray) -> np.ndarray:
    """(3, 3) rows e1, e2, e3: an orthonormal frame whose e3 is the directions' mean (any frame
    when they cancel out)."""
    axis = dirs.mean(axis=0)
    axis = axis / np.linalg.norm(axis) if np.linalg.norm(axis) > 1e-6 else np.array([0, 0, 1.0])
    helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(helper, axis)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(axis, e1), axis])


def point_spacing(points: Points, tree=None) -> float:
    """The median distance from a point to its nearest neighbour (a sample of them); tree: the
    points' cKDTree, if one is built."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points) if tree is None else tree
    probe = points[position_sample(points, 2000, SAMPLE_QUANTUM_M)]
    return float(np.median(tree.query(probe, k=2)[0][:, 1]))


def visible_from(
    points: Points,
    viewpoint: np.ndarray,
    depth_m: float = HIDDEN_DEPTH_M,
    spacing_m: float | None = None,
) -> np.ndarray:
    """(n,) bool: the points a scanner at `viewpoint` (3,) sees, each no further than `depth_m`
    behind the nearest point in its direction. Directions are binned in pixels four times the
    points' median nearest-neighbour distance (`point_spacing`, unless given) seen from there:
    on an irregular scan about twice their mean spacing, so that few pixels lack a point of
    the near surface to hide the far one (at twice the distance, 20 % of a sphere's far half
    showed through)."""
    points = np.asarray(points, np.float64)
    rel = points - np.asarray(viewpoint, np.float64)
    dist = np.linalg.norm(rel, axis=1)
    dirs = rel / np.maximum(dist, 1e-12)[:, None]
    spacing = point_spacing(points) if spacing_m is None else spacing_m
    pixel = 4.0 * spacing / float(np.median(dist))
    local = dirs @ _ray_frame(dirs).T
    # angles about the frame's e2 axis and up from its e1-e3 plane: every direction has a pixel
    u = np.floor(np.arctan2(local[:, 0], local[:, 2]) / pixel).astype(np.int64)
    v = np.floor(np.arcsin(np.clip(local[:, 1], -1.0, 1.0)) / pixel).astype(np.int64)
    u, v = u - u.min(), v - v.min()
    _, key = np.unique(u * (v.max() + 1) + v, return_inverse=True)
    nearest = np.full(key.max() + 1, np.inf)
    np.minimum.at(nearest, key, dist)
    return dist <= nearest[key] + depth_m


def surrounding(points: Points, viewpoint: np.ndarray) -> bool:
    """Whether the scan lies on every side of `viewpoint` (a closed scan exported about its own
    centre) or hides a share of itself from it (a scan from more than one side)."""
    points = np.asarray(points, np.float64)
    rel = points - np.asarray(viewpoint, np.float64)
    dirs = rel / np.maximum(np.linalg.norm(rel, axis=1), 1e-12)[:, None]
    if np.linalg.norm(dirs.mean(axis=0)) < SURROUND_SPREAD:
        return True
    return float(np.mean(~visible_from(points, viewpoint))) > HIDDEN_SHARE
