"""colour stage: decoding, chart sampling and detection, correction registry, errors."""
from __future__ import annotations

import importlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

from pipeline import InputError, StageContext
from tests.paths import SHARED_DATA
from visemesh.texture import images

C = importlib.import_module("stages.colour")

CHART = "ColorChecker24 - After November 2014"
DATA = SHARED_DATA / "colour"
# Camera cross-talk times a warm light, a stop under: many dE2000 off before correction.
CAST = (np.array([[0.80, 0.16, 0.04], [0.10, 0.78, 0.12], [0.03, 0.20, 0.77]])
        * [[1.0], [0.75], [0.45]] * 0.6)


def chart_photo(width=480, height=360, cast=CAST, gamma=1.0, seed=0):
    """A linear-light photo of a ColorChecker on a grey backdrop, with a colour cast.

    Returns (image (h, w, 3) float32 linear, corners (4, 2): centres of patches 1, 6, 24, 19).
    """
    rng = np.random.default_rng(seed)
    ref = C.reference_rgb(CHART)
    img = np.full((height, width, 3), 0.18, np.float32)
    pitch, x0, y0 = 50, 90, 60
    img[y0 - 10:y0 + 4 * pitch, x0 - 10:x0 + 6 * pitch] = 0.01   # the card's black frame
    for k in range(24):
        col, row = k % 6, k // 6
        img[y0 + row * pitch + 4:y0 + (row + 1) * pitch - 4,
            x0 + col * pitch + 4:x0 + (col + 1) * pitch - 4] = ref[k]
    img = np.clip(img @ cast.T, 0, None) ** gamma
    img = img + rng.normal(0, 0.001, img.shape).astype(np.float32)
    centres = np.array([[x0 + (c + 0.5) * pitch - 0.5, y0 + (r + 0.5) * pitch - 0.5]
                        for c, r in ((0, 0), (5, 0), (5, 3), (0, 3))])
    return np.clip(img, 0, 1).astype(np.float32), centres


def write_image(path: Path, image: np.ndarray, fmt: str = "uint16", encode=True) -> None:
    import OpenImageIO as oiio

    data = images.srgb_encode(image) if encode else image
    if fmt == "uint8":
        data = np.rint(data * 255).astype(np.uint8)
    elif fmt == "uint16":
        data = np.rint(data * 65535).astype(np.uint16)
    channels = 1 if data.ndim == 2 else data.shape[2]
    spec = oiio.ImageSpec(data.shape[1], data.shape[0], channels, fmt)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec)
    out.write_image(np.ascontiguousarray(data))
    out.close()


def test_reference_is_linear_rec709_of_the_chart():
    ref = C.reference_rgb(CHART)
    assert ref.shape == (24, 3)
    # The neutral ramp is neutral and decreasing; white is ~0.9 reflectance.
    grey = ref[18:24]
    assert np.all(np.diff(grey.mean(axis=1)) < 0)
    assert np.abs(grey - grey.mean(axis=1, keepdims=True)).max() < 0.04   # white is a bit warm
    assert 0.8 < grey[0].mean() < 0.95
    # sRGB-encoded dark skin is near the published (115, 82, 68).
    assert np.allclose(images.srgb_encode(ref[0]) * 255, [115, 82, 68], atol=4)


def test_unknown_chart_is_an_input_error():
    with pytest.raises(InputError, match="chart 'nope' is unknown"):
        C.reference_rgb("nope")


def test_delta_e_zero_for_equal_and_positive_otherwise():
    ref = C.reference_rgb(CHART)
    assert np.allclose(C.delta_e2000(ref, ref), 0)
    assert (C.delta_e2000(ref, ref * 0.8) > 1).all()


def test_patch_centres_follow_a_homography():
    corners = np.array([[10.0, 20.0], [260.0, 30.0], [250.0, 180.0], [15.0, 170.0]])
    centres = C.patch_centres(corners)
    assert centres.shape == (24, 2)
    assert np.allclose(centres[[0, 5, 23, 18]], corners)


@pytest.mark.parametrize("method", sorted(C.CORRECTION_METHODS))
def test_each_method_corrects_a_cast_chart(method):
    img, corners = chart_photo()
    out, rep = C.correct_photo(img, CHART, method, 2, corners, linearise=False)
    assert out.shape == img.shape and out.dtype == np.float32
    assert rep["de2000_before"]["mean"] > 8
    assert rep["de2000_after"]["mean"] < 1.0
    assert len(rep["patches"]) == 24 and rep["patches"][0]["name"] == "dark skin"


def test_grey_ramp_undoes_a_tone_curve_a_matrix_cannot():
    img, corners = chart_photo(gamma=1.25)
    _, plain = C.correct_photo(img, CHART, "Cheung 2004", 2, corners, linearise=False)
    _, ramp = C.correct_photo(img, CHART, "Cheung 2004", 2, corners, linearise=True)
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
    img[5:25, 5:25] = np.clip(teeth @ cast.T, 0, 1)              # a patch outside the chart
    assert img[..., 0].max() == 1.0                              # the camera clipped red
    out, rep = C.correct_photo(img, CHART, "Finlayson 2015", 3, corners, linearise=True)
    assert 19 in rep["clipped_patches"] and 4 > len(rep["clipped_patches"]) > 0
    assert rep["patches"][18]["clipped_channels"] == [0]
    assert rep["de2000_after"]["mean"] < 1.0
    got = np.median(out[8:22, 8:22].reshape(-1, 3), axis=0)
    assert C.delta_e2000(got[None].astype(np.float64), teeth[None])[0] < 1.5
    # A noiseless dim chart: its white patch is the photo's brightest value, not clipped.
    dim, corners = chart_photo()
    dim = np.round(dim, 2)
    _, rep = C.correct_photo(dim, CHART, "Finlayson 2015", 3, corners, linearise=True)
    assert rep["clipped_patches"] == []


def test_median_sampling_ignores_specks():
    img, corners = chart_photo()
    speckled = img.copy()
    rng = np.random.default_rng(1)
    ys, xs = rng.integers(0, img.shape[0], 300), rng.integers(0, img.shape[1], 300)
    speckled[ys, xs] = 1.0
    assert np.allclose(C.sample_patches(speckled, corners), C.sample_patches(img, corners),
                       atol=0.01)


def test_auto_detection_finds_the_synthetic_chart(tmp_path):
    img, corners = chart_photo(width=640, height=480)
    found = C.find_chart(img, C.reference_rgb(CHART), "photo")
    assert np.abs(found - corners).max() < 0.3 * 50      # within 0.3 patch pitch


def test_no_chart_found_says_how_to_give_corners():
    img = np.full((240, 320, 3), 0.2, np.float32)
    with pytest.raises(InputError, match="no 24-patch colour chart found.*chart_corners_px"):
        C.find_chart(img, C.reference_rgb(CHART), "aa.tif")


@pytest.mark.parametrize("fmt", ["uint8", "uint16"])
def test_read_photo_decodes_srgb_to_linear(tmp_path, fmt):
    img, _ = chart_photo()
    path = tmp_path / f"p_{fmt}.tif"
    write_image(path, img, fmt)
    got = C.read_photo(path, "srgb_display")
    assert got.shape == img.shape and got.dtype == np.float32
    assert np.abs(got - img).max() < (0.01 if fmt == "uint8" else 0.001)


def test_read_photo_png_with_alpha(tmp_path):
    img, _ = chart_photo()
    rgba = np.concatenate([images.srgb_encode(img), np.ones(img.shape[:2] + (1,))], axis=2)
    write_image(tmp_path / "p.png", rgba, "uint8", encode=False)
    assert C.read_photo(tmp_path / "p.png", "srgb_display").shape == img.shape


def test_greyscale_photo_is_rejected(tmp_path):
    write_image(tmp_path / "g.tif", np.full((20, 30), 0.5), "uint8")
    with pytest.raises(InputError, match=r"g.tif: 3 channels expected, got 1 \(greyscale\)"):
        C.read_photo(tmp_path / "g.tif", "srgb_display", "g.tif")


def test_cmyk_photo_is_rejected(tmp_path):
    import OpenImageIO as oiio

    spec = oiio.ImageSpec(8, 8, 4, "uint8")
    spec.channelnames = ("C", "M", "Y", "K")
    spec.attribute("tiff:ColorSpace", "CMYK")
    buf = oiio.ImageBuf(spec)
    buf.write(str(tmp_path / "c.tif"))
    with pytest.raises(InputError, match="c.tif: CMYK photo.*re-export it as RGB"):
        C.read_photo(tmp_path / "c.tif", "srgb_display", "c.tif")


def test_unknown_encoding_is_rejected(tmp_path):
    with pytest.raises(InputError, match="encoding 'sRGBish' is not an OCIO colour space"):
        C.read_photo(tmp_path / "x.tif", "sRGBish")


def test_unreadable_photo_is_rejected(tmp_path):
    (tmp_path / "x.tif").write_bytes(b"not an image")
    with pytest.raises(InputError, match="x.tif: OpenImageIO cannot read it"):
        C.read_photo(tmp_path / "x.tif", "srgb_display", "x.tif")


def _run(tmp_path, photo, corners=(), neutral=None, item="aa"):
    out = tmp_path / "out"
    ctx = StageContext.for_test(C.STAGE, out, inputs={"photo": photo, "neutral": neutral},
                                item=item,
                                settings={"camera.encoding": "srgb_display", "camera.chart": CHART,
                                          "camera.chart_corners_px": corners})
    C.STAGE.run(ctx, C.Params())
    return out


def test_a_photo_without_a_chart_takes_the_neutral_photos_correction(tmp_path):
    img, _ = chart_photo(width=640, height=480)
    write_image(tmp_path / "sil.tif", img)
    neutral = _run(tmp_path / "sil", tmp_path / "sil.tif", item="sil")
    # the same light, no chart: a backdrop and three of the chart's colours, cast alike
    ref = C.reference_rgb(CHART)
    bare = np.full((480, 640, 3), 0.18, np.float32)
    for k, (y, x) in zip((1, 13, 15), ((60, 60), (200, 300), (330, 450))):
        bare[y:y + 60, x:x + 60] = ref[k]
    write_image(tmp_path / "aa.tif", np.clip(bare @ CAST.T, 0, 1).astype(np.float32))
    out = _run(tmp_path / "aa", tmp_path / "aa.tif", neutral=neutral / "colour.json")
    rep = json.loads((out / "colour.json").read_text())
    own = json.loads((neutral / "colour.json").read_text())
    assert rep["correction_from"].startswith("sil.tif (the neutral's photo")
    assert rep["chart_found_by"] is None and rep["matrix"] == own["matrix"]
    lin = images.read_exr(out / "photo_linear.exr")
    for k, (y, x) in zip((1, 13, 15), ((60, 60), (200, 300), (330, 450))):
        got = np.median(lin[y + 10:y + 50, x + 10:x + 50].reshape(-1, 3), axis=0)
        assert C.delta_e2000(got[None], ref[k][None])[0] < 2.0, k     # the cast is gone
    # the neutral's own photo must show the chart
    with pytest.raises(InputError, match="no 24-patch colour chart found.*neutral viseme's photo"):
        _run(tmp_path / "n2", tmp_path / "aa.tif", item="sil")


def test_run_writes_exr_and_report_deterministically(tmp_path):
    img, corners = chart_photo()
    write_image(tmp_path / "aa.tif", img)
    a = _run(tmp_path / "a", tmp_path / "aa.tif", corners.tolist())
    b = _run(tmp_path / "b", tmp_path / "aa.tif", corners.tolist())
    for name in ("photo_linear.exr", "colour.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    rep = json.loads((a / "colour.json").read_text())
    assert rep["method"] == "Finlayson 2015" and rep["chart_found_by"] == "session chart_corners_px"
    assert rep["de2000_after"]["mean"] < 1.5 < 8 < rep["de2000_before"]["mean"]
    lin = images.read_exr(a / "photo_linear.exr")
    ref = C.reference_rgb(CHART)
    assert np.abs(C.sample_patches(lin, corners) - ref).max() < 0.03


def test_bad_corners_are_an_input_error(tmp_path):
    img, _ = chart_photo()
    write_image(tmp_path / "aa.tif", img)
    with pytest.raises(InputError, match="4 \\[x, y\\] pairs expected"):
        _run(tmp_path, tmp_path / "aa.tif", [[1, 2], [3, 4]])


@pytest.mark.shared_data("colour")
@pytest.mark.parametrize("stem", ["classic", "source1_img"])
def test_real_charts_are_found_and_corrected(stem):
    ann = json.loads((DATA / f"{stem}.patches.json").read_text())
    truth = np.array([p["center_xy"] for p in sorted(ann["patches"], key=lambda p: p["patch"])])
    pitch = np.linalg.norm(truth[1] - truth[0])
    img = C.read_photo(DATA / f"{stem}.png", "srgb_display")
    found = C.patch_centres(C.find_chart(img, C.reference_rgb(CHART), stem))
    assert np.abs(found - truth).max() < 0.35 * pitch        # every patch identified
    _, rep = C.correct_photo(img, CHART, "Finlayson 2015", 3, None, stem)
    assert rep["de2000_after"]["mean"] < 0.5 * rep["de2000_before"]["mean"]
