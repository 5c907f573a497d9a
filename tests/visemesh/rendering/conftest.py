"""Fixtures of the rendering tests."""

from __future__ import annotations

import pytest

from tests import synthetic_face as sf
from tests.visemesh.rendering.helpers import uniform_textures


@pytest.fixture(scope="module")
def face3():
    data = sf.face(n_visemes=3, grid=12, texture_px=16)
    data["textures"] = uniform_textures([(0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (0.2, 0.5, 0.05)])
    return data
