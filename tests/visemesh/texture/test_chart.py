"""The chart: reference colours, the patch grid, patch sampling."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import InputError
from tests.visemesh.texture.charts import CHART, chart_photo
from visemesh.texture import images
from visemesh.texture.chart import patch_centres, reference_rgb, sample_patches


def test_reference_is_linear_rec709_of_the_chart():
    ref = reference_rgb(CHART)
    assert ref.shape == (24, 3)
    # The neutral ramp is neutral and decreasing; white is ~0.9 reflectance.
    grey = ref[18:24]
    assert np.all(np.diff(grey.mean(axis=1)) < 0)
    assert np.abs(grey - grey.mean(axis=1, keepdims=True)).max() < 0.04  # white is a bit warm
    assert 0.8 < grey[0].mean() < 0.95
    # sRGB-encoded dark skin is near the published (115, 82, 68).
    assert np.allclose(images.srgb_encode(ref[0]) * 255, [115, 82, 68], atol=4)


def test_unknown_chart_is_an_input_error():
    with pytest.raises(InputError, match="chart 'nope' is unknown"):
        reference_rgb("nope")


def test_patch_centres_follow_a_homography():
    corners = np.array([[10.0, 20.0], [260.0, 30.0], [250.0, 180.0], [15.0, 170.0]])
    centres = patch_centres(corners)
    assert centres.shape == (24, 2)
    assert np.allclose(centres[[0, 5, 23, 18]], corners)


def test_median_sampling_ignores_specks():
    img, corners = chart_photo()
    speckled = img.copy()
    rng = np.random.default_rng(1)
    ys, xs = rng.integers(0, img.shape[0], 300), rng.integers(0, img.shape[1], 300)
    speckled[ys, xs] = 1.0
    assert np.allclose(sample_patches(speckled, corners), sample_patches(img, corners), atol=0.01)
