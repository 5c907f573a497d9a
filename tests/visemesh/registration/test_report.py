"""registration.report: the fit's distances, the mouth's points measured apart."""

from __future__ import annotations

import numpy as np

from visemesh.registration.report import fit_errors, landmark_sources


def test_fit_errors_measure_mouth_points_apart():
    # a flat skin with a square hole; points seen through it lie 5 mm behind
    g = np.linspace(-0.02, 0.02, 21)
    xx, yy = np.meshgrid(g, g)
    v = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], axis=1)
    f = []
    for i in range(20):
        for j in range(20):
            k = i * 21 + j
            if abs(g[j] + 0.001) < 0.006 and abs(g[i] + 0.001) < 0.006:
                continue  # the opening
            f += [(k, k + 1, k + 22), (k, k + 22, k + 21)]
    f = np.array(f)
    rng = np.random.default_rng(0)
    skin_pts = np.column_stack([rng.uniform(-0.018, 0.018, (400, 2)), np.zeros(400)])
    skin_pts = skin_pts[np.max(np.abs(skin_pts[:, :2]), axis=1) > 0.008]
    mouth = np.column_stack([rng.uniform(-0.004, 0.004, (50, 2)), np.full(50, -0.005)])
    scan = np.vstack([skin_pts, mouth])
    inside = np.r_[np.zeros(len(skin_pts), bool), np.ones(50, bool)]
    lips = np.ones(len(v), bool)
    with_mouth, _ = fit_errors(scan, v, f, lips)
    apart, _ = fit_errors(scan, v, f, lips, inside)
    assert with_mouth["lips"]["p95_mm"] > 3.0  # the teeth counted against the skin
    assert apart["lips"]["p95_mm"] < 1e-6 and apart["mouth_interior_points"] == 50


def test_each_landmark_says_where_it_came_from_and_how_far_the_fit_ended_from_it():
    fitted = np.zeros((68, 3))
    fitted[5] = np.nan  # a landmark the template lacks
    given = {30: np.array([0.0, 0.0, 0.002])}
    found = {"ibug_62": [0.0, 0.001, 0.0], "ibug_30": [1.0, 1.0, 1.0]}  # given wins
    sources, counts = landmark_sources(fitted, given, found)
    assert sources["30"] == {"source": "given", "off_mm": 2.0}
    assert sources["62"] == {"source": "scan profile", "off_mm": 1.0}
    assert sources["0"] == {"source": "template", "off_mm": None} and "5" not in sources
    assert counts == {"given": 1, "photo": 0, "scan profile": 1, "template": 65}
    # the photo's come before the profiles' and say how sure they are
    photo = {62: np.array([0.0, 0.0, 0.003]), 30: np.ones(3)}
    sources, counts = landmark_sources(fitted, given, found, photo, {62: 7.5})
    assert sources["62"] == {"source": "photo", "off_mm": 3.0, "contrast": 7.5}
    assert sources["30"]["source"] == "given"
    assert counts == {"given": 1, "photo": 1, "scan profile": 0, "template": 65}
