"""geometry.mesh: the similarity fit and the closest points on a mesh."""

from __future__ import annotations

import numpy as np
import pytest

from visemesh.geometry.mesh import closest_points_on_mesh, umeyama


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(30, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    s, r, t = umeyama(a, 1.3 * a @ q.T + [1, 2, 3])
    assert s == pytest.approx(1.3) and np.allclose(r, q) and np.allclose(t, [1, 2, 3])


def test_closest_points_on_mesh_reference():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2]])
    d, p = closest_points_on_mesh(np.array([[0.2, 0.2, 0.5], [2, 0, 0], [-1, -1, 0]]), v, f)
    assert np.allclose(d, [0.5, 1.0, np.sqrt(2)]) and np.allclose(p[0], [0.2, 0.2, 0])
