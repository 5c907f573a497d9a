"""registration.jaw: the start's lips stretched to the corners found."""

from __future__ import annotations

import numpy as np
import pytest

from visemesh.registration.generic_face import generic_face
from visemesh.registration.jaw import stretch_to_corners
from visemesh.registration.regions import skin_submesh, template_regions


@pytest.fixture(scope="module")
def template():
    return generic_face()


def test_stretch_to_corners_scales_the_lips_sideways_and_leaves_the_face(template):
    """Corners found 20 % further apart about a midpoint 1 mm to the left: the lips' distances
    from the mouth's centre grow by 1.2 about the new centre, the nose and the chin stay."""
    ids, _ = skin_submesh(template)
    remap = -np.ones(len(template["part"]), np.int64)
    remap[ids] = np.arange(len(ids))
    lm = remap[template["landmarks"]]
    skin = template["vertices"][ids].astype(np.float64)
    regions = template_regions(skin, lm, 0.012)
    axes = (np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]))
    centre = 0.5 * (skin[lm[48], 0] + skin[lm[54], 0])
    moved = centre + 0.001
    right, left = skin[lm[48]].copy(), skin[lm[54]].copy()
    right[0] = moved + 1.2 * (right[0] - centre)
    left[0] = moved + 1.2 * (left[0] - centre)
    out, factor = stretch_to_corners(skin, lm, regions, right, left, axes)
    assert factor == pytest.approx(1.2, abs=1e-4)
    assert np.allclose(out[lm[[48, 54]]], [right, left], atol=1e-9)
    for i in (49, 59, 61, 67, 53, 55, 63, 65):  # both sides of the lips
        assert out[lm[i], 0] - moved == pytest.approx(1.2 * (skin[lm[i], 0] - centre), abs=2e-4)
    assert np.allclose(out[:, 1:], skin[:, 1:])  # sideways only
    assert np.allclose(out[lm[[30, 8, 0, 16]]], skin[lm[[30, 8, 0, 16]]])
