"""Synthetic point clouds for the cleanup tests."""

from __future__ import annotations

import numpy as np


def sphere_cap():
    """A 0.1 m radius cap facing a scanner at the origin, 0.2 mm noise, 1 % outliers."""
    rng = np.random.default_rng(3)
    n = 20000
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] > 0.5][:12000]
    pts = np.array([0, 0, -0.6]) + 0.1 * d + rng.normal(0, 0.0002, (len(d), 1)) * d
    out = pts[rng.integers(len(pts), size=120)] + rng.uniform(-0.03, 0.03, (120, 3))
    return np.vstack([pts, out]), len(pts)
