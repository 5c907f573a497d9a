"""geometry.views: what a scanner at a position sees, and whether a scan lies around it."""

from __future__ import annotations

import numpy as np

from visemesh.geometry.views import surrounding, visible_from


def sphere(n: int = 20000, radius: float = 0.1, seed: int = 0) -> np.ndarray:
    """Points spread evenly over a whole sphere about the origin (a closed scan)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    return radius * d / np.linalg.norm(d, axis=1, keepdims=True)


def test_from_outside_a_closed_surface_its_near_half_is_seen():
    points = sphere()
    seen = visible_from(points, np.array([0.0, 0.0, 1.0]))
    # from 1 m a 0.1 m sphere shows a cap reaching to 84 degrees from its pole, 45 % of it
    assert 0.43 < seen.mean() < 0.48
    assert (points[seen][:, 2] < -0.02).mean() < 0.03  # little from behind the equator
    assert seen[points[:, 2] > 0.02].mean() > 0.99  # and nearly all of the front


def test_a_one_view_scan_does_not_surround_its_scanner_a_closed_one_does():
    points = sphere()
    front = points[visible_from(points, np.array([0.0, 0.0, 1.0]))]
    assert not surrounding(front, np.array([0.0, 0.0, 1.0]))  # what a scanner there took
    assert surrounding(points, np.zeros(3))  # a turntable's, exported about its centre
    assert surrounding(points, np.array([0.0, 0.0, 1.0]))  # the back hides behind the front
    assert not surrounding(front + [0.0, 0.0, -0.5], np.array([0.0, 0.0, 0.5]))
