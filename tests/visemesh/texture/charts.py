"""A synthetic ColorChecker photo for the colour tests, and photo files in any encoding."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from visemesh.texture import images
from visemesh.texture.chart import reference_rgb

CHART = "ColorChecker24 - After November 2014"
# Camera cross-talk times a warm light, a stop under: many dE2000 off before correction.
CAST = (
    np.array([[0.80, 0.16, 0.04], [0.10, 0.78, 0.12], [0.03, 0.20, 0.77]])
    * [[1.0], [0.75], [0.45]]
    * 0.6
)


def chart_photo(width=480, height=360, cast=CAST, gamma=1.0, seed=0):
    """A linear-light photo of a ColorChecker on a grey backdrop, with a colour cast.

    Returns (image (h, w, 3) float32 linear, corners (4, 2): centres of patches 1, 6, 24, 19).
    """
    rng = np.random.default_rng(seed)
    ref = reference_rgb(CHART)
    img = np.full((height, width, 3), 0.18, np.float32)
    pitch, x0, y0 = 50, 90, 60
    img[y0 - 10 : y0 + 4 * pitch, x0 - 10 : x0 + 6 * pitch] = 0.01  # the card's black frame
    for k in range(24):
        col, row = k % 6, k // 6
        img[
            y0 + row * pitch + 4 : y0 + (row + 1) * pitch - 4,
            x0 + col * pitch + 4 : x0 + (col + 1) * pitch - 4,
        ] = ref[k]
    img = np.clip(img @ cast.T, 0, None) ** gamma
    img = img + rng.normal(0, 0.001, img.shape).astype(np.float32)
    centres = np.array(
        [
            [x0 + (c + 0.5) * pitch - 0.5, y0 + (r + 0.5) * pitch - 0.5]
            for c, r in ((0, 0), (5, 0), (5, 3), (0, 3))
        ]
    )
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
