"""rendering.blend: the visemes a frame uses and the CPU reference of the blend."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import InputError
from tests.visemesh.rendering.helpers import uniform_textures
from visemesh.rendering.blend import active_visemes, blend_textures, blend_vertices
from visemesh.texture.images import srgb_decode, srgb_encode


def test_srgb_transfer_reference_and_round_trip():
    assert srgb_encode(np.array([0.0, 1.0]))[1] == pytest.approx(1.0)
    assert srgb_encode(np.array([0.18]))[0] == pytest.approx(0.4614, abs=1e-4)
    x = np.linspace(0, 1, 101)
    np.testing.assert_allclose(srgb_decode(srgb_encode(x)), x, atol=1e-12)


def test_active_visemes_drops_zeros_renormalises_and_caps():
    idx, w = active_visemes(np.array([0.0, 0.25, 0.0, 0.75]))
    assert idx.tolist() == [1, 3] and w.dtype == np.float32
    np.testing.assert_allclose(w, [0.25, 0.75])
    idx, w = active_visemes(np.full(20, 0.05), max_active=4)
    assert idx.tolist() == [0, 1, 2, 3]
    assert w.sum() == pytest.approx(1.0)
    with pytest.raises(InputError, match="no positive weight"):
        active_visemes(np.zeros(3))


def test_blend_vertices_and_textures_reference():
    v = np.stack([np.zeros((4, 3)), np.ones((4, 3))]).astype(np.float32)
    out = blend_vertices(v, np.array([0, 1]), np.array([0.25, 0.75], np.float32))
    assert out.shape == (4, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out, 0.75)
    tex = uniform_textures([(0, 0, 0), (1, 1, 1)], px=2)
    lin = blend_textures(tex, np.array([0, 1]), np.array([0.5, 0.5]))
    enc = blend_textures(tex, np.array([0, 1]), np.array([0.5, 0.5]), "encoded")
    np.testing.assert_allclose(lin, 0.5, atol=1e-6)
    np.testing.assert_allclose(enc, srgb_decode(0.5), atol=1e-6)  # darker: ~0.214
    with pytest.raises(InputError, match="blend_space"):
        blend_textures(tex, np.array([0]), np.array([1.0]), "rgb")
