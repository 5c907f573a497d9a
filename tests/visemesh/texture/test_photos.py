"""Reading photos: decoding to linear light, and the photos refused."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import InputError
from tests.visemesh.texture.charts import chart_photo, write_image
from visemesh.texture import images
from visemesh.texture.photos import read_photo


@pytest.mark.parametrize("fmt", ["uint8", "uint16"])
def test_read_photo_decodes_srgb_to_linear(tmp_path, fmt):
    img, _ = chart_photo()
    path = tmp_path / f"p_{fmt}.tif"
    write_image(path, img, fmt)
    got = read_photo(path, "srgb_display")
    assert got.shape == img.shape and got.dtype == np.float32
    assert np.abs(got - img).max() < (0.01 if fmt == "uint8" else 0.001)


def test_read_photo_png_with_alpha(tmp_path):
    img, _ = chart_photo()
    rgba = np.concatenate([images.srgb_encode(img), np.ones(img.shape[:2] + (1,))], axis=2)
    write_image(tmp_path / "p.png", rgba, "uint8", encode=False)
    assert read_photo(tmp_path / "p.png", "srgb_display").shape == img.shape


def test_greyscale_photo_is_rejected(tmp_path):
    write_image(tmp_path / "g.tif", np.full((20, 30), 0.5), "uint8")
    with pytest.raises(InputError, match=r"g.tif: 3 channels expected, got 1 \(greyscale\)"):
        read_photo(tmp_path / "g.tif", "srgb_display", "g.tif")


def test_cmyk_photo_is_rejected(tmp_path):
    import OpenImageIO as oiio

    spec = oiio.ImageSpec(8, 8, 4, "uint8")
    spec.channelnames = ("C", "M", "Y", "K")
    spec.attribute("tiff:ColorSpace", "CMYK")
    buf = oiio.ImageBuf(spec)
    buf.write(str(tmp_path / "c.tif"))
    with pytest.raises(InputError, match="c.tif: CMYK photo.*re-export it as RGB"):
        read_photo(tmp_path / "c.tif", "srgb_display", "c.tif")


def test_unknown_encoding_is_rejected(tmp_path):
    with pytest.raises(InputError, match="encoding 'sRGBish' is not an OCIO colour space"):
        read_photo(tmp_path / "x.tif", "sRGBish")


def test_unreadable_photo_is_rejected(tmp_path):
    (tmp_path / "x.tif").write_bytes(b"not an image")
    with pytest.raises(InputError, match="x.tif: OpenImageIO cannot read it"):
        read_photo(tmp_path / "x.tif", "srgb_display", "x.tif")
