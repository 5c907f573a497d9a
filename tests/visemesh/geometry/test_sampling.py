"""geometry.sampling: a sample decided by the points' positions."""

from __future__ import annotations

import numpy as np
import pytest

from tests.visemesh.geometry import clouds
from visemesh.geometry.sampling import position_sample


@pytest.fixture(scope="module")
def sphere_cap():
    return clouds.sphere_cap()


def test_a_position_sample_is_the_same_points_whatever_their_order(sphere_cap):
    pts, _ = sphere_cap
    rng = np.random.default_rng(3)
    chosen = position_sample(pts, 1000, 1e-3)
    assert len(chosen) == 1000 and np.all(np.diff(chosen) > 0)
    order = rng.permutation(len(pts))
    shuffled = order[position_sample(pts[order], 1000, 1e-3)]
    assert np.array_equal(np.sort(shuffled), chosen)
    jittered = position_sample(pts + rng.normal(0, 1e-9, pts.shape), 1000, 1e-3)
    assert np.array_equal(jittered, chosen)
    # a draw, not a pattern: each half of the cap keeps its share, within sampling noise
    left = pts[:, 0] < np.median(pts[:, 0])
    assert abs(left[chosen].mean() - 0.5) < 0.05
    # points that share a cell (here: repeated) are told apart by their place in it
    twice = np.repeat(pts[:300], 2, axis=0)
    assert len(np.unique(position_sample(twice, 400, 1e-3))) == 400
    assert np.array_equal(position_sample(pts[:50], 1000, 1e-3), np.arange(50))
