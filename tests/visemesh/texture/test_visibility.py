"""What the camera sees: edges, outline, backdrop."""

from __future__ import annotations

import numpy as np

from visemesh.texture.visibility import backdrop_pixels, edge_pixels, outline_pixels, widen


def test_part_boundaries_are_edges_even_without_a_depth_jump():
    """The cavity joins the lips without a step in depth; where the depth buffer's nearest part
    changes is an edge all the same, `margin_px` wide on either side."""
    zbuf = np.full((20, 30), 0.5, np.float32)
    labels = np.zeros((20, 30), np.int16)
    labels[:, 15:] = 4
    assert not widen(edge_pixels(zbuf, 0.004), 2).any()
    edges = widen(edge_pixels(zbuf, 0.004, labels), 2)
    assert edges[:, 12:18].all()
    assert not edges[:, :12].any() and not edges[:, 18:].any()


def test_outline_pixels_ring_the_mesh_but_not_its_holes():
    """A disc of depth with a hole in it: the pixels within the margin of the disc's outer edge
    are its outline, the hole's rim (the eyes' openings) is not."""
    yy, xx = np.mgrid[:64, :64]
    r = np.hypot(yy - 31.5, xx - 31.5)
    zbuf = np.where(r < 25, 0.5, np.inf).astype(np.float32)
    zbuf[(np.abs(yy - 31.5) < 3) & (np.abs(xx - 31.5) < 3)] = np.inf
    ring = outline_pixels(zbuf, 2)
    assert ring[r < 25].any() and not ring[r >= 25].any()
    assert ring[(r > 22.5) & (r < 24.5)].all()
    assert not ring[(r > 5) & (r < 21)].any()


def _portrait(h=120, w=160, seed=0):
    """A grey backdrop (0.16, a little noise) with a skin-coloured ellipse, a grey spot inside
    it, and a chart: a dark frame ringing a patch of the backdrop's own grey."""
    rng = np.random.default_rng(seed)
    photo = 0.16 + rng.normal(0, 0.002, (h, w, 3)).astype(np.float32)
    yy, xx = np.mgrid[:h, :w]
    face = ((yy - 60) / 45) ** 2 + ((xx - 60) / 35) ** 2 < 1
    photo[face] = (0.45, 0.25, 0.2)
    photo[(np.abs(yy - 60) < 3) & (np.abs(xx - 50) < 3)] = 0.16  # grey inside the face
    frame = (np.abs(yy - 60) < 20) & (np.abs(xx - 130) < 15)
    photo[frame] = 0.03
    patch = (np.abs(yy - 60) < 10) & (np.abs(xx - 130) < 6)
    photo[patch] = 0.16
    return photo, face, frame


def test_backdrop_is_the_borders_plain_colour_reached_from_the_border():
    """The backdrop is where the border's grey reaches: not the face, not a grey spot inside
    it, not the chart's grey patch ringed by its dark frame; on a coarser depth image too."""
    photo, face, frame = _portrait()
    back = backdrop_pixels(photo, photo.shape[:2], 1.0)
    assert np.array_equal(back, ~face & ~frame)
    half = backdrop_pixels(photo, (60, 80), 0.5)
    assert half.shape == (60, 80)
    assert np.array_equal(half, back[::2, ::2])


def test_a_border_that_is_no_plain_backdrop_marks_nothing():
    photo, _, _ = _portrait()
    rng = np.random.default_rng(1)
    photo[:, :12] = rng.random((photo.shape[0], 12, 3))  # a room at the left edge
    assert not backdrop_pixels(photo, photo.shape[:2], 1.0).any()
