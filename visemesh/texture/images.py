"""Image files and the sRGB transfer function, shared by the stages that read and write images.

EXR files are linear light (docs/design.md); PNG files are 8-bit display previews. Both are
written through OpenImageIO without time stamps, so the same pixels give the same bytes (the
cache's early cutoff depends on it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline import InputError
from visemesh.formats import Image

LINEAR_SPACE = "lin_rec709_scene"


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB transfer function: linear [0, 1] -> encoded [0, 1], clipped; float64."""
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """Inverse of `srgb_encode`: encoded [0, 1] -> linear [0, 1]; float64."""
    x = np.clip(np.asarray(encoded, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


def write_exr(
    path: Path, image: Image, half: bool = False, colour_space: str = LINEAR_SPACE
) -> None:
    """Write (h, w, 3) float linear RGB as OpenEXR (zip compression), no time stamp."""
    import OpenImageIO as oiio

    image = np.ascontiguousarray(image, np.float32)
    spec = oiio.ImageSpec(
        image.shape[1], image.shape[0], image.shape[2], "half" if half else "float"
    )
    spec.attribute("oiio:ColorSpace", colour_space)
    spec.attribute("compression", "zip")
    spec.attribute("DateTime", "")  # else OpenEXR output stamps the time: not reproducible
    write_image(path, image, spec)


def write_png(path: Path, image: np.ndarray) -> None:
    """Write (h, w) or (h, w, c) uint8 as PNG, no time stamp."""
    import OpenImageIO as oiio

    image = np.asarray(image, np.uint8)
    if image.ndim == 2:
        image = image[..., None]  # OpenImageIO misreads a 2-D buffer (scrambled rows)
    image = np.ascontiguousarray(image)
    channels = image.shape[2]
    spec = oiio.ImageSpec(image.shape[1], image.shape[0], channels, "uint8")
    spec.attribute("DateTime", "")
    write_image(path, image, spec)


def write_image(path: Path, image: np.ndarray, spec: object) -> None:
    import OpenImageIO as oiio

    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(path), spec):
        raise OSError(f"{path}: cannot write ({oiio.geterror()})")
    try:
        if not out.write_image(image):
            raise OSError(f"{path}: cannot write ({out.geterror()})")
    finally:
        out.close()


def read_exr(path: Path, fix: str = "re-run the stage that wrote it") -> Image:
    """Read the first three channels of any image OpenImageIO reads: (h, w, 3) float32, in the
    file's own encoding (linear for EXR). InputError names the file and ``fix``."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise InputError(f"{path}: cannot read ({oiio.geterror().strip()}); {fix}")
    try:
        spec = inp.spec()
        if spec.nchannels < 3:
            raise InputError(f"{path}: {spec.nchannels} channel(s), RGB expected; {fix}")
        pixels = inp.read_image(0, 0, 0, 3, "float")
    finally:
        inp.close()
    return np.asarray(pixels, np.float32).reshape(spec.height, spec.width, 3)


def read_png(path: Path, fix: str = "re-run the stage that wrote it") -> np.ndarray:
    """Read an 8-bit image as (h, w, c) uint8, as stored (sRGB for PNG). InputError names the
    file and ``fix``."""
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(path))
    if buf.has_error:
        raise InputError(f"{path}: cannot read ({buf.geterror().strip()}); {fix}")
    pixels = buf.get_pixels(oiio.UINT8)
    return np.ascontiguousarray(pixels.reshape(buf.spec().height, buf.spec().width, -1))
