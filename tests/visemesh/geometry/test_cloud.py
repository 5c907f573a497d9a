"""geometry.cloud: outliers, thinning, normals toward the scanner, bad scans."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import InputError
from tests.visemesh.geometry import clouds
from visemesh.geometry.cloud import Params, clean, statistical_outliers


@pytest.fixture(scope="module")
def sphere_cap():
    return clouds.sphere_cap()


def test_outliers_removed_and_normals_face_scanner(sphere_cap):
    pts, n_in = sphere_cap
    kept, normals, report = clean(pts, np.zeros(3), Params())
    assert report["points_in"] == len(pts)
    assert report["kept"] == len(kept) == len(normals)
    # most injected outliers go, few inliers go
    off = np.abs(np.linalg.norm(kept - [0, 0, -0.6], axis=1) - 0.1)
    assert np.sum(off > 0.008) <= 3  # nearly every outlier clear of the surface goes
    assert np.sum(off > 0.003) <= 25  # of 120 injected, some land within mm of it
    assert len(kept) > 0.97 * n_in
    assert normals.dtype == np.float32
    assert np.allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-4)
    assert np.all((normals * (0 - kept)).sum(1) > 0)


def test_statistical_test_flags_isolated_points():
    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(np.arange(40), np.arange(40), [0], indexing="ij"), -1).reshape(
        -1, 3
    )
    pts = np.vstack([grid * 0.001, [[0.02, 0.02, 0.05]]])
    flags = statistical_outliers(pts + rng.normal(0, 1e-5, pts.shape), 8, 3.0)
    assert flags[-1] and flags[:-1].sum() == 0


def test_thinning_keeps_one_point_per_cell_and_covers_the_scan(sphere_cap):
    pts, _ = sphere_cap
    kept, _, report = clean(pts, np.zeros(3), Params(spacing_m=0.004))
    from scipy.spatial import cKDTree

    assert report["thinned_away"] > 0 and report["spacing_m"] == 0.004
    # the cap (0.0314 m^2) crosses 1960-3900 cells of 4 mm; a point per cell, the one nearest
    # its centre, lies a few mm from the next and within a cell's diagonal of every point
    assert 1900 < len(kept) < 4000
    d, _ = cKDTree(kept).query(kept, k=2)
    assert 0.002 < np.median(d[:, 1]) < 0.005
    inliers, _, _ = clean(pts, np.zeros(3), Params())
    assert cKDTree(kept).query(inliers)[0].max() < 0.004 * np.sqrt(3)
    again, _, _ = clean(pts, np.zeros(3), Params(spacing_m=0.004))
    assert np.array_equal(kept, again)  # the same subset on every call


def test_a_scan_over_the_point_budget_is_thinned_to_it(sphere_cap):
    pts, n = sphere_cap
    kept, _, report = clean(pts, np.zeros(3), Params())
    assert report["thinned_away"] == 0 and report["spacing_m"] == 0.0  # under the budget
    kept, _, report = clean(pts, np.zeros(3), Params(max_points=3000))
    assert 2700 <= len(kept) <= 3000 and report["spacing_m"] > 0.002
    assert report["thinned_away"] == len(pts) - len(kept) - report["outliers_removed"]
    assert report["outliers_removed"] > 0  # the outlier tests still ran


def test_a_dense_scans_stray_points_go_before_it_is_thinned():
    """1 % of strays sprinkled over a dense scan each hold a cell of the thinning grid to
    themselves; thinned first, they were half of the thinned cloud and the outlier tests
    kept most of them (a 5M-point bust then failed to fit)."""
    rng = np.random.default_rng(4)
    surface = np.c_[rng.uniform(-0.1, 0.1, (300000, 2)), np.zeros(300000)] + [0, 0, -0.5]
    strays = surface[rng.integers(0, 300000, 3000)] + rng.uniform(-0.02, 0.02, (3000, 3))
    kept, _, report = clean(np.vstack([surface, strays]), np.zeros(3), Params(max_points=5000))
    # (all but those within a cell, 2.8 mm, of the surface: about 7 % of them)
    assert report["outliers_sparse_cells"] > 2600
    assert np.mean(np.abs(kept[:, 2] + 0.5) < 0.003) > 0.998  # none further than a cell
    assert 4000 < len(kept) <= 5000


def test_bad_scans():
    rng = np.random.default_rng(1)
    with pytest.raises(InputError, match="at least 1000 needed"):
        clean(rng.random((50, 3)), np.zeros(3), Params())
    with pytest.raises(InputError, match="millimetres"):
        clean(rng.random((5000, 3)) * 200, np.zeros(3), Params())
