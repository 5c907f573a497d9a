"""registration.nonrigid: the scan's border, free space seen past the lips."""

from __future__ import annotations

import numpy as np

from visemesh.registration.nonrigid import FreeSpace, scan_border


def test_scan_border_ignores_range_noise_along_the_normal():
    """A 60 x 60 mm patch seen as a range image (a 1 mm grid) with 0.4 mm of range noise: only
    its rim is border. Without the normals the noise alone flagged a quarter of the inside
    (and the fit of a noisy ICT scan diverged)."""
    rng = np.random.default_rng(2)
    g = np.arange(-0.03, 0.0301, 0.001)
    xx, yy = np.meshgrid(g, g)
    xy = np.c_[xx.ravel(), yy.ravel()] + rng.normal(0, 1e-4, (xx.size, 2))
    pts = np.c_[xy, rng.normal(0, 0.0004, len(xy))]
    normals = np.tile([0.0, 0.0, 1.0], (len(xy), 1))
    inside = np.max(np.abs(xy), axis=1) < 0.025
    rim = np.max(np.abs(xy), axis=1) > 0.0295
    with_normals = scan_border(pts, 12, normals)
    assert with_normals[inside].mean() < 0.02 and with_normals[rim].mean() > 0.9
    assert scan_border(pts, 12)[inside].mean() > 0.1


def test_free_space_tucks_a_vertex_the_scanner_saw_past_behind_the_edge():
    """A lower lip (a plane at 0.5 m, below y = 0) and the back of the mouth 5 cm behind it,
    seen through the opening above: a lip vertex standing 3 mm up in the opening, at the lip's
    depth, is where the scanner saw the back wall; it goes behind the lip's edge on the ray of
    the edge, at its own distance. Vertices on the lip or behind the wall stay."""
    y, x = np.meshgrid(np.arange(-0.02, 0.02, 0.0005), np.arange(-0.01, 0.01, 0.0005))
    x, y = x.ravel(), y.ravel()
    lip = y < 0
    scan = np.c_[x, y, np.where(lip, -0.5, -0.55) * np.ones_like(x)]
    free = FreeSpace(scan, np.zeros(3), np.array([0.0, 1.0, 0.0]), 0.002, 0.004)
    verts = np.array([[0.0, 0.003, -0.5], [0.0, -0.005, -0.5], [0.0, 0.003, -0.56]])
    ids, targets = free.tuck(verts, np.array([-1.0, -1.0, -1.0]))
    assert ids.tolist() == [0]
    t = targets[0]
    assert -0.0012 < t[1] < 0.0 and abs(t[0]) < 0.0006
    assert abs(np.linalg.norm(t) - np.linalg.norm(verts[0])) < 1e-9  # its own distance
    assert abs(t[2] + 0.5) < 0.0005


def test_free_space_counts_a_ray_onto_the_mouth_interior_as_seen_past():
    """The upper teeth 1.5 mm behind a lower-lip vertex are within the free-space tolerance (2
    mm), so by depth alone the scanner did not see past it. Told that those points are the
    mouth's interior, it did, and its target is behind the lip's edge, not on the teeth."""
    y, x = np.meshgrid(np.arange(-0.02, 0.02, 0.0005), np.arange(-0.01, 0.01, 0.0005))
    x, y = x.ravel(), y.ravel()
    lip = y < 0
    scan = np.c_[x, y, np.where(lip, -0.5, -0.5035) * np.ones_like(x)]
    free = FreeSpace(scan, np.zeros(3), np.array([0.0, 1.0, 0.0]), 0.002, 0.004)
    vertex = np.array([[0.0, 0.002, -0.502]])
    ids, _ = free.tuck(vertex, np.array([-1.0]))
    assert ids.tolist() == []
    ids, targets = free.tuck(vertex, np.array([-1.0]), interior=~lip)
    assert ids.tolist() == [0]
    assert -0.0012 < targets[0, 1] < 0.0  # just behind the lip's edge at y = 0
