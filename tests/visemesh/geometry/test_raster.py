"""The triangle rasteriser: coverage, barycentrics, depth, clipping."""

from __future__ import annotations

import numpy as np

from visemesh.geometry.raster import rasterise


def test_rasterise_covers_the_triangle_area_with_exact_barycentrics():
    tri = np.array([[[2.3, 1.7], [40.2, 5.1], [10.4, 30.9]]])
    pix, t, bary, _ = rasterise(tri, 50, 40)
    (ax, ay), (bx, by), (cx, cy) = tri[0] - tri[0, 0]
    area = 0.5 * abs(bx * cy - cx * by)
    assert abs(len(pix) - area) < 0.05 * area
    assert (t == 0).all() and bary.dtype == np.float32
    xy = np.c_[pix % 50, pix // 50]
    assert np.allclose(bary @ tri[0], xy, atol=1e-3)
    assert np.allclose(bary.sum(axis=1), 1, atol=1e-5)


def test_rasterise_interpolates_depth_and_clips_to_the_image():
    tri = np.array([[[-10.0, -10.0], [30.0, -10.0], [-10.0, 30.0]]])
    pix, _, _, z = rasterise(tri, 16, 16, depth=np.array([[1.0, 1.0, 1.0]]))
    assert pix.min() >= 0 and pix.max() < 256 and np.allclose(z, 1.0)
