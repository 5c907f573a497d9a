"""Pooling the upper teeth's colours over the open visemes."""

from __future__ import annotations

import numpy as np

from visemesh.texture.teeth import pool_texels, with_pooled_interior


def test_pool_is_the_median_per_texel():
    a, b, c = (np.full((4, 4, 3), x, np.float32) for x in (0.1, 0.9, 0.8))
    texels = np.array([0, 5, 15])
    assert np.allclose(pool_texels([a, b, c], texels), 0.8)


def test_the_interior_pooled_onto_the_neutral_and_nothing_else():
    neutral = np.full((8, 8, 3), 0.5, np.float32)  # the closed mouth's lip-pink everywhere
    opened = [np.full((8, 8, 3), x, np.float32) for x in (0.9, 0.7, 0.8)]
    interior = np.zeros((8, 8), bool)
    interior[2:4, 2:6] = True
    in_atlas = np.zeros((8, 8), bool)
    in_atlas[1:7, 1:7] = True
    out, taken = with_pooled_interior(neutral, opened, interior, in_atlas)
    assert taken == 8 and np.allclose(out[interior], 0.8)  # each texel's median
    assert np.allclose(out[in_atlas & ~interior], 0.5)  # the skin stays the neutral's
    same, none = with_pooled_interior(neutral, [], interior, in_atlas)  # no open mouth
    assert none == 0 and np.array_equal(same, neutral)


def test_the_interior_pooled_over_the_photos_that_saw_it():
    neutral = np.full((4, 4, 3), 0.5, np.float32)
    opened = [np.full((4, 4, 3), x, np.float32) for x in (0.9, 0.2, 0.3)]
    interior = np.zeros((4, 4), bool)
    interior[1, 1:3] = True
    seen = [np.zeros((4, 4), bool) for _ in opened]
    seen[0][1, 1] = True  # only the first photo saw texel (1, 1); none saw (1, 2)
    out, _ = with_pooled_interior(neutral, opened, interior, np.ones((4, 4), bool), seen)
    assert np.allclose(out[1, 1], 0.9) and np.allclose(out[1, 2], 0.3)  # else all three's
