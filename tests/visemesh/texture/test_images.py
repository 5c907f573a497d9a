"""Image files and the sRGB transfer function (stages/images.py)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import InputError
from visemesh.texture import images


def test_srgb_reference_values_and_round_trip():
    np.testing.assert_allclose(
        images.srgb_encode(np.array([0.0, 0.0031308, 0.18, 1.0])),
        [0.0, 0.04045, 0.46136, 1.0],
        atol=1e-4,
    )
    x = np.linspace(0, 1, 101)
    np.testing.assert_allclose(images.srgb_decode(images.srgb_encode(x)), x, atol=1e-12)
    np.testing.assert_allclose(images.srgb_encode(np.array([-1.0, 2.0])), [0.0, 1.0])  # clipped


def test_exr_round_trip_and_same_bytes_twice(tmp_path):
    image = np.random.default_rng(0).random((5, 7, 3)).astype(np.float32)
    images.write_exr(tmp_path / "a.exr", image)
    images.write_exr(tmp_path / "b.exr", image)
    assert (tmp_path / "a.exr").read_bytes() == (tmp_path / "b.exr").read_bytes()
    np.testing.assert_array_equal(images.read_exr(tmp_path / "a.exr"), image)


@pytest.mark.parametrize("shape", [(4, 6), (4, 6, 1), (4, 6, 3)])
def test_png_keeps_every_pixel_in_place(tmp_path, shape):
    # A 2-D array once came back scrambled through OpenImageIO.
    image = (np.arange(np.prod(shape)) * 7 % 256).astype(np.uint8).reshape(shape)
    images.write_png(tmp_path / "a.png", image)
    import OpenImageIO as oiio

    back = oiio.ImageInput.open(str(tmp_path / "a.png"))
    pixels = np.asarray(back.read_image(0, 0, 0, back.spec().nchannels, "uint8"))
    back.close()
    np.testing.assert_array_equal(pixels.reshape(image.shape), image)


def test_unreadable_image_names_the_file_and_the_fix(tmp_path):
    bad = tmp_path / "broken.exr"
    bad.write_bytes(b"not an image")
    with pytest.raises(InputError, match=r"broken.exr: cannot read .*; re-run bake"):
        images.read_exr(bad, fix="re-run bake")
