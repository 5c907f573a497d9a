"""registration.lips: the lip constraints (edges in view, loop sides, priors, onto the scan)."""

from __future__ import annotations

import numpy as np
import pytest

from visemesh.registration.generic_face import generic_face
from visemesh.registration.lips import (
    lip_edge_height,
    lip_edges_in_view,
    lip_landmark_prior,
    loop_sides,
    onto_scan,
)
from visemesh.registration.params import Params
from visemesh.registration.regions import LIP_LANDMARKS, skin_mouth_loop, skin_submesh


@pytest.fixture(scope="module")
def template():
    return generic_face()


def _open_mouth_scan(leak: bool = False) -> np.ndarray:
    """An open mouth on a 0.5 mm image grid seen from the origin down -z (image plane at 0.5 m):
    upper lip (z = -0.5) down to the image row b = 0, the upper teeth 8 mm behind it in the
    three rows below, the back of the mouth (-0.55) down to b = -8 mm, the lower lip (-0.503)
    from b = -8.5 mm down. leak: a tenth of the lower lip's samples lie 20 mm behind it
    instead (what ICT's sampling lets through a lip)."""
    b, a = np.meshgrid(np.arange(-40, 24) * 0.0005, np.arange(-20, 20) * 0.0005)
    a, b = a.ravel(), b.ravel()
    depth = np.select([b > -0.00025, b > -0.00175, b > -0.00825], [0.5, 0.508, 0.55], 0.503)
    if leak:
        lower = np.flatnonzero(b <= -0.008)
        depth[lower[::10]] += 0.02
    return np.c_[a * depth / 0.5, b * depth / 0.5, -depth]


def test_lip_edges_in_view_finds_each_lips_edge():
    """Rim vertices standing 3 mm into the opening get the last sample of their own lip: the
    upper lip's at y = 0 (not the teeth just below it, which are level with the lips in the
    image), the lower lip's at b = -8.5 mm (y = -8.55 at its depth), also with samples of what
    lies behind leaking through the lower lip. A closed mouth has no edge; neither has a
    corner (side 0)."""
    axes = (np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]))
    rim = np.array([[0.0, -0.003, -0.5], [0.0, -0.005, -0.503], [0.004, -0.004, -0.5]])
    side = np.array([1.0, -1.0, 0.0])
    for leak in (False, True):
        scan = _open_mouth_scan(leak)
        ids, edge = lip_edges_in_view(scan, np.zeros(3), axes, rim, side, 0.001, 0.006, 0.003)
        assert ids.tolist() == [0, 1]
        assert abs(edge[0, 1]) < 1e-9 and abs(edge[0, 2] + 0.5) < 1e-9
        assert edge[1, 1] == pytest.approx(-0.0085 * 0.503 / 0.5) and edge[1, 2] == -0.503
    b, a = np.meshgrid(np.arange(-40, 24) * 0.0005, np.arange(-20, 20) * 0.0005)
    closed = np.c_[a.ravel(), b.ravel(), np.full(a.size, -0.5)]
    ids, _ = lip_edges_in_view(closed, np.zeros(3), axes, rim, side, 0.001, 0.006, 0.003)
    assert ids.tolist() == []


def test_loop_sides_split_the_template_loop_at_its_corners(template):
    """The generic template's inner-lip loop: 61-63 on the upper lip's arc, 65-67 on the lower
    lip's, the corners 60 and 64 on neither."""
    ids, _ = skin_submesh(template)
    loop = skin_mouth_loop(template, ids)
    remap = -np.ones(len(template["part"]), np.int64)
    remap[ids] = np.arange(len(ids))
    side = loop_sides(
        template["vertices"][ids][loop], (np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]))
    )
    at = {k: side[list(loop).index(remap[template["landmarks"][k]])] for k in range(60, 68)}
    assert [at[k] for k in (61, 62, 63)] == [1.0] * 3
    assert [at[k] for k in (65, 66, 67)] == [-1.0] * 3
    assert at[60] == at[64] == 0.0
    assert (side == 1.0).sum() == (side == -1.0).sum() == len(loop) // 2 - 1


def _lip_reference(template):
    return template["vertices"][template["landmarks"][list(LIP_LANDMARKS)]].astype(float)


def test_lip_landmark_prior_averages_independent_landmark_noise(template):
    """The lip landmarks moved as a jaw opens them (the lower lip down, more at the middle) and
    perturbed by 1.5 mm as the issue's ICT landmarks are: after the prior they lie nearer the
    truth on average (the noise partly cancels between neighbours, mirror partners and the
    corners' pairs)."""
    ref = _lip_reference(template)
    lateral = np.array([1.0, 0.0, 0.0])
    lower = ref[:, 1] < ref[:, 1].mean()
    true = ref.copy()
    true[lower, 1] -= 0.004 + 0.003 * np.cos(np.pi * ref[lower, 0] / 0.05)
    rng = np.random.default_rng(5)
    before, after = [], []
    for _ in range(200):
        given = true + rng.normal(0, 0.0015 / np.sqrt(3), true.shape)
        out = lip_landmark_prior(given, ref, lateral, Params())
        before.append(np.linalg.norm(given - true, axis=1).mean())
        after.append(np.linalg.norm(out - true, axis=1).mean())
    assert np.mean(after) < 0.85 * np.mean(before)
    off = Params(lip_contour_smoothing=0.0, lip_symmetry=0.0, lip_corner_pairing=0.0)
    assert np.allclose(lip_landmark_prior(given, ref, lateral, off), given)


def test_lip_landmark_prior_keeps_a_real_departure(template):
    """Noise-free landmarks where the lower inner lip's midpoint (iBUG 66) alone went 8 mm down
    (a wide "aa" bends the inner contour that sharply): no landmark moves a millimetre."""
    ref = _lip_reference(template)
    true = ref.copy()
    true[66 - 48, 1] -= 0.008
    out = lip_landmark_prior(true, ref, np.array([1.0, 0.0, 0.0]), Params())
    assert np.linalg.norm(out - true, axis=1).max() < 0.001


def test_onto_scan_moves_a_landmark_along_the_normal_only():
    """A plane scan (1 mm grid at z = 0): a landmark 0.8 mm in front of it lands on it where it
    was across it; one 5 mm off (beyond reach) stays."""
    g = np.arange(-0.02, 0.0201, 0.001)
    xx, yy = np.meshgrid(g, g)
    scan = np.c_[xx.ravel(), yy.ravel(), np.zeros(xx.size)]
    normals = np.tile([0.0, 0.0, 1.0], (len(scan), 1))
    pts = np.array([[0.0023, -0.0041, 0.0008], [0.0, 0.0, 0.005]])
    out, moved = onto_scan(pts, scan, normals, 0.002)
    assert moved == 1
    assert np.allclose(out[0], [0.0023, -0.0041, 0.0], atol=1e-9)
    assert np.array_equal(out[1], pts[1])


def test_lip_edge_height_finds_an_open_lips_edge_and_not_the_tongue():
    """A mouth 10 mm open seen from the front (sheets at z = 0, 0.5 mm grid): the upper lip
    ends at y = 0, the lower at y = -10 mm. A given 62 0.8 mm too high is 0.8 mm above its edge;
    with a tongue out between the lips 3.5 mm above the lower lip, the lower lip's 66 gets no
    edge (the tongue's is too far to be its own)."""
    g = np.arange(-0.01, 0.01, 0.0005)
    xx, yy = np.meshgrid(g, np.arange(-0.02, 0.01, 0.0005))
    x, y = xx.ravel(), yy.ravel()
    lips = (y >= -1e-9) | (y <= -0.010 + 1e-9)
    scan = np.c_[x[lips], y[lips], np.zeros(lips.sum())]
    axes = (np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]))
    assert lip_edge_height(np.array([0.0, 0.0008, 0.0]), scan, axes, -1.0) == pytest.approx(
        -0.0008, abs=1e-6
    )
    assert lip_edge_height(np.array([0.0, -0.0112, 0.0]), scan, axes, 1.0) == pytest.approx(
        0.0012, abs=1e-6
    )
    tongue = (np.abs(x) < 0.005) & (y > -0.010 + 1e-9) & (y <= -0.0065 + 1e-9)
    with_tongue = np.r_[scan, np.c_[x[tongue], y[tongue], np.zeros(tongue.sum())]]
    assert lip_edge_height(np.array([0.0, -0.0102, 0.0]), with_tongue, axes, 1.0) is None
    assert lip_edge_height(np.array([0.0, 0.05, 0.0]), scan, axes, 1.0) is None  # nothing there
