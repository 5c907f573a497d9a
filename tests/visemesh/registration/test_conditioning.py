"""The fit is a function of the scan's surface, not of how its points are listed or of their
last digits: a real head bust (../shared/data/real-head) fitted as it comes, then with its
points shuffled, and with 1e-9 m of jitter, vertex by vertex within the issue's 0.3 mm (with
half of it to spare). Before, a shuffle moved vertices by up to 12 mm (the reverse term drew
its scan points by their place in the array) and a jitter by up to 4 mm (a match crossing a
hard distance or angle limit in one run and not in the other, grown over the iterations)."""

from __future__ import annotations

import numpy as np
import pytest

from tests import real_head
from visemesh.geometry.cloud import Params as CleanParams
from visemesh.geometry.cloud import clean
from visemesh.registration.fit import fit_viseme
from visemesh.registration.generic_face import generic_face
from visemesh.registration.params import Params

BOUND_M = 0.00015


def fit_pair(template, neutral_scan: np.ndarray, viseme_scan: np.ndarray):
    """The neutral fitted from the template, and a second take fitted from the neutral (as
    every other viseme is: the scanner's view, the jaw and the lips' profiles come in)."""
    fitted = []
    neutral = None
    for points in (neutral_scan, viseme_scan):
        kept, normals, _ = clean(points, np.zeros(3), CleanParams())
        full, *_ = fit_viseme(
            template, kept, normals.astype(float), {}, np.zeros(3), neutral, Params()
        )
        neutral = full if neutral is None else neutral
        fitted.append(full)
    return fitted


@pytest.fixture(scope="module")
def template():
    return generic_face(1.25, 4.0)


@pytest.fixture(scope="module")
def scans():
    return real_head.bust_scan(seed=0)["points"], real_head.bust_scan(seed=1)["points"]


@pytest.fixture(scope="module")
def as_given(template, scans):
    return fit_pair(template, *scans)


@pytest.mark.shared_data("real-head")
@pytest.mark.parametrize("change", ["shuffled", "jittered"])
def test_the_same_scan_fits_the_same_mesh(template, scans, as_given, change):
    rng = np.random.default_rng(7)
    if change == "shuffled":
        changed = [points[rng.permutation(len(points))] for points in scans]
    else:
        changed = [points + rng.normal(0.0, 1e-9, points.shape) for points in scans]
    for before, after in zip(as_given, fit_pair(template, *changed)):
        assert np.linalg.norm(after - before, axis=1).max() < BOUND_M
