"""Pooling the upper teeth's colours over the open visemes."""

from __future__ import annotations

import numpy as np

from visemesh.texture.teeth import pool_texels


def test_pool_is_the_median_per_texel():
    a, b, c = (np.full((4, 4, 3), x, np.float32) for x in (0.1, 0.9, 0.8))
    texels = np.array([0, 5, 15])
    assert np.allclose(pool_texels([a, b, c], texels), 0.8)
