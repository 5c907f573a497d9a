"""Colour correction: the methods, the grey ramp, clipped patches, finding the chart."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline import InputError
from tests.paths import SHARED_DATA
from tests.visemesh.texture.charts import CAST, CHART, chart_photo
from visemesh.texture.chart import patch_centres, reference_rgb
from visemesh.texture.correction import CORRECTION_METHODS, correct_photo, delta_e2000, find_chart
from visemesh.texture.photos import read_photo

DATA = SHARED_DATA / "colour"


def test_delta_e_zero_for_equal_and_positive_otherwise():
    ref = reference_rgb(CHART)
    assert np.allclose(delta_e2000(ref, ref), 0)
    assert (delta_e2000(ref, ref * 0.8) > 1).all()


@pytest.mark.parametrize("method", sorted(CORRECTION_METHODS))
def test_each_method_corrects_a_cast_chart(method):
    img, corners = chart_photo()
    out, rep = correct_photo(img, CHART, method, 2, corners, linearise=False)
    assert out.shape == img.shape and out.dtype == np.float32
    assert rep["de2000_before"]["mean"] > 8
    assert rep["de2000_after"]["mean"] < 1.0
    assert len(rep["patches"]) == 24 and rep["patches"][0]["name"] == "dark skin"


def test_grey_ramp_undoes_a_tone_curve_a_matrix_cannot():
    img, corners = chart_photo(gamma=1.25)
    _, plain = correct_photo(img, CHART, "Cheung 2004", 2, corners, linearise=False)
    _, ramp = correct_photo(img, CHART, "Cheung 2004", 2, corners, linearise=True)
    assert ramp["de2000_after"]["mean"] < 0.6 * plain["de2000_after"]["mean"]
    assert ramp["de2000_after"]["mean"] < 1.5


def test_patches_the_camera_clipped_take_no_part_in_the_fit():
    """A warm cast bright enough that the red channel clips on the white patch and the
    brightest warm ones: those are reported, left out of the ramp and the fit, and a bright
    near-neutral colour that did not clip (teeth, albedo 0.62 0.58 0.48) comes out right.
    Fitted with the clipped patches in, the ramp's top segment mapped red 0.96-1.0 onto
    0.59-0.88 (the demo's teeth came out dE2000 15 off)."""
    cast = CAST * [[2.3], [1.3], [1.0]]
    img, corners = chart_photo(cast=cast)
    teeth = np.array([0.62, 0.58, 0.48])
    img[5:25, 5:25] = np.clip(teeth @ cast.T, 0, 1)  # a patch outside the chart
    assert img[..., 0].max() == 1.0  # the camera clipped red
    out, rep = correct_photo(img, CHART, "Finlayson 2015", 3, corners, linearise=True)
    assert 19 in rep["clipped_patches"] and 4 > len(rep["clipped_patches"]) > 0
    assert rep["patches"][18]["clipped_channels"] == [0]
    assert rep["de2000_after"]["mean"] < 1.0
    got = np.median(out[8:22, 8:22].reshape(-1, 3), axis=0)
    assert delta_e2000(got[None].astype(np.float64), teeth[None])[0] < 1.5
    # A noiseless dim chart: its white patch is the photo's brightest value, not clipped.
    dim, corners = chart_photo()
    dim = np.round(dim, 2)
    _, rep = correct_photo(dim, CHART, "Finlayson 2015", 3, corners, linearise=True)
    assert rep["clipped_patches"] == []


def test_auto_detection_finds_the_synthetic_chart(tmp_path):
    img, corners = chart_photo(width=640, height=480)
    found = find_chart(img, reference_rgb(CHART), "photo")
    assert np.abs(found - corners).max() < 0.3 * 50  # within 0.3 patch pitch


def test_no_chart_found_says_how_to_give_corners():
    img = np.full((240, 320, 3), 0.2, np.float32)
    with pytest.raises(InputError, match="no 24-patch colour chart found.*chart_corners_px"):
        find_chart(img, reference_rgb(CHART), "aa.tif")


@pytest.mark.shared_data("colour")
@pytest.mark.parametrize("stem", ["classic", "source1_img"])
def test_real_charts_are_found_and_corrected(stem):
    ann = json.loads((DATA / f"{stem}.patches.json").read_text())
    truth = np.array([p["center_xy"] for p in sorted(ann["patches"], key=lambda p: p["patch"])])
    pitch = np.linalg.norm(truth[1] - truth[0])
    img = read_photo(DATA / f"{stem}.png", "srgb_display")
    found = patch_centres(find_chart(img, reference_rgb(CHART), stem))
    assert np.abs(found - truth).max() < 0.35 * pitch  # every patch identified
    _, rep = correct_photo(img, CHART, "Finlayson 2015", 3, None, stem)
    assert rep["de2000_after"]["mean"] < 0.5 * rep["de2000_before"]["mean"]
