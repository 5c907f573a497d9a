"""Reading a studio photo: OpenImageIO opens it (RGB or RGBA, any bit depth) and converts it
from its declared OCIO encoding to linear Rec.709; the cheap checks made before a run.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import InputError
from visemesh.formats import Image
from visemesh.texture.images import LINEAR_SPACE

WORKING_SPACE = LINEAR_SPACE
MIN_PHOTO_PX = 64  # a side shorter than this cannot show a chart to sample
MAX_PHOTO_PIXELS = 200_000_000  # beyond any camera: decoded as float it fills gigabytes


def known_colour_spaces() -> list[str]:
    """Names and aliases of OpenImageIO's OCIO colour spaces."""
    return list(_colour_spaces())


@functools.lru_cache(maxsize=1)
def _colour_spaces() -> tuple[str, ...]:
    # Loading the config takes ~0.1 s: once per process, not once per photo.
    import OpenImageIO as oiio

    cfg = oiio.ColorConfig()
    names = list(cfg.getColorSpaceNames())
    for name in list(names):
        names += list(cfg.getAliases(name))
    return tuple(names)


def check_encoding(encoding: str) -> None:
    """InputError unless ``encoding`` is a colour space (or alias) of OpenImageIO's config."""
    if not isinstance(encoding, str) or encoding not in _colour_spaces():
        raise InputError(
            f"session [camera] encoding {encoding!r} is not an OCIO colour space "
            f"of OpenImageIO's config; use e.g. 'srgb_display', 'lin_rec709_scene', "
            f"'g22_rec709' or 'lin_ap1' (run `oiiotool --colorconfiginfo` for all)"
        )


def open_photo(path: Path, label: str) -> Any:
    """OpenImageIO's ImageInput on a photo, checked to be RGB or RGBA; the caller closes it.
    InputError names the photo (``label``) when it does not open or is CMYK or grey."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise InputError(
            f"{label}: OpenImageIO cannot read it ({_one_line(oiio.geterror())}); "
            f"export the photo as TIFF, PNG, JPEG or EXR"
        )
    try:
        spec = inp.spec()
        attrs = {a.name: a.value for a in spec.extra_attribs}
        cmyk = (
            tuple(spec.channelnames[:4]) == ("C", "M", "Y", "K")
            or attrs.get("tiff:PhotometricInterpretation") == 5
            or any(k.endswith("ColorSpace") and str(v).upper() == "CMYK" for k, v in attrs.items())
        )
        if cmyk:
            raise InputError(
                f"{label}: CMYK photo; a camera photo is RGB: re-export it as RGB "
                f"(e.g. 16-bit TIFF in the declared encoding)"
            )
        if spec.nchannels < 3:
            kind = "greyscale" if spec.nchannels == 1 else "grey + alpha"
            raise InputError(
                f"{label}: 3 channels expected, got {spec.nchannels} ({kind}); "
                f"re-export the photo as RGB"
            )
    except BaseException:
        inp.close()
        raise
    return inp


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def read_photo(path: Path, encoding: str, name: str | None = None) -> Image:
    """Read a photo with OpenImageIO and convert it from ``encoding`` to lin_rec709_scene.

    path     : any file OpenImageIO reads; RGB or RGBA (alpha dropped), any bit depth.
    encoding : an OCIO colour space name or alias of OpenImageIO's config ("srgb_display").
    name     : how to name the file in messages (default: the path).
    Returns (h, w, 3) float32, linear Rec.709, row 0 at the top.
    """
    import OpenImageIO as oiio

    label = name or str(path)
    check_encoding(encoding)
    inp = open_photo(path, label)
    try:
        spec = inp.spec()
        pixels = inp.read_image(0, 0, 0, 3, "float")
        if pixels is None:
            raise InputError(
                f"{label}: cannot decode pixels ({_one_line(inp.geterror())}); re-export the photo"
            )
    finally:
        inp.close()
    pixels = np.asarray(pixels, np.float32).reshape(spec.height, spec.width, 3)
    if encoding in ("lin_rec709_scene", "lin_rec709", "lin_srgb", "Linear Rec.709 (sRGB)"):
        return np.ascontiguousarray(pixels)
    buf = oiio.ImageBuf(oiio.ImageSpec(spec.width, spec.height, 3, "float"))
    buf.set_pixels(oiio.ROI(), pixels)
    out = oiio.ImageBufAlgo.colorconvert(buf, encoding, WORKING_SPACE)
    if out.has_error:
        raise InputError(
            f"{label}: cannot convert from {encoding!r} to {WORKING_SPACE} "
            f"({out.geterror().strip()}); check session [camera] encoding"
        )
    return np.ascontiguousarray(out.get_pixels("float").reshape(spec.height, spec.width, 3))


def check_photo(path: Path, label: str) -> tuple[int, int]:
    """Open a photo as `read_photo` does and read its last row, which a file cut short lacks
    (a full decode would cost ten times more); returns (width, height). InputError names the
    photo: unreadable, not RGB(A), an implausible size, cut short."""
    inp = open_photo(path, label)
    try:
        spec = inp.spec()
        width, height = spec.width, spec.height
        if min(width, height) < MIN_PHOTO_PX or width * height > MAX_PHOTO_PIXELS:
            raise InputError(
                f"{label}: {width}x{height} pixels is not a plausible photo (at "
                f"least {MIN_PHOTO_PX} a side, at most {MAX_PHOTO_PIXELS // 10**6} "
                f"megapixels); export the camera's photo at its own size"
            )
        last = inp.read_scanlines(0, 0, height - 1, height, 0, 0, 3, "float")
        error = _one_line(inp.geterror())  # read, so OpenImageIO has none pending at exit
        if last is None:
            raise InputError(
                f"{label}: cannot decode its pixels ({error or 'no data'}); the "
                f"file is cut short or damaged: re-export or re-transfer the photo"
            )
    finally:
        inp.close()
    return width, height
