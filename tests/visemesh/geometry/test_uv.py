"""geometry.uv: xatlas on the neutral fit, reused by every viseme; Taubin smoothing."""

from __future__ import annotations

import numpy as np
import pytest

from visemesh.geometry.uv import build_atlas
from visemesh.registration.generic_face import generic_face


@pytest.fixture(scope="module")
def atlas():
    g = generic_face(h_fine_mm=2.5, h_coarse_mm=6.0)  # coarse: xatlas time grows with faces
    return g, build_atlas(g["vertices"], g["faces"], 512, 2)


def test_covers_every_face_in_unit_square(atlas):
    g, (uv, faces_uv, vmap, info) = atlas
    assert uv.dtype == np.float32 and faces_uv.dtype == np.int32 and vmap.dtype == np.int32
    assert faces_uv.shape == g["faces"].shape
    assert np.array_equal(vmap[faces_uv], g["faces"])  # same triangles, same order
    assert uv.min() >= 0 and uv.max() <= 1
    assert info["charts"] >= 1


def test_no_overlapping_charts(atlas):
    g, (uv, faces_uv, _, _) = atlas
    # rasterise every triangle's centre-sampled texels at 512 px: no texel claimed twice
    px = 512
    owner = np.full((px, px), -1)
    clashes = 0
    tri = uv[faces_uv] * px
    for f, t in enumerate(tri):
        lo = np.floor(t.min(0)).astype(int)
        hi = np.ceil(t.max(0)).astype(int)
        xs, ys = np.meshgrid(np.arange(lo[0], hi[0]) + 0.5, np.arange(lo[1], hi[1]) + 0.5)
        p = np.stack([xs.ravel(), ys.ravel()], 1)
        a, b, c = t
        den = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])
        if abs(den) < 1e-12:
            continue
        l1 = ((p[:, 0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (p[:, 1] - a[1])) / den
        l2 = ((b[0] - a[0]) * (p[:, 1] - a[1]) - (p[:, 0] - a[0]) * (b[1] - a[1])) / den
        inside = (l1 > 1e-6) & (l2 > 1e-6) & (l1 + l2 < 1 - 1e-6)
        q = p[inside].astype(int)
        q = q[(q >= 0).all(1) & (q < px).all(1)]
        clashes += int(np.sum(owner[q[:, 1], q[:, 0]] >= 0))
        owner[q[:, 1], q[:, 0]] = f
    assert clashes == 0


def test_deterministic(atlas):
    g, (uv, faces_uv, vmap, _) = atlas
    uv2, f2, v2, _ = build_atlas(g["vertices"], g["faces"], 512, 2)
    assert np.array_equal(uv, uv2) and np.array_equal(faces_uv, f2) and np.array_equal(vmap, v2)


def test_taubin_smoothing_keeps_a_plane_and_removes_a_spike():
    from visemesh.geometry.uv import taubin_smooth

    xs, ys = np.meshgrid(np.arange(8.0), np.arange(8.0))
    v = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(64)])
    idx = np.arange(64).reshape(8, 8)
    a, b, c, d = (
        idx[:-1, :-1].ravel(),
        idx[:-1, 1:].ravel(),
        idx[1:, 1:].ravel(),
        idx[1:, :-1].ravel(),
    )
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    assert np.allclose(taubin_smooth(v, f, 10)[:, 2], 0.0)
    spiky = v.copy()
    spiky[27, 2] = 1.0
    assert taubin_smooth(spiky, f, 10)[27, 2] < 0.3
