"""A contact sheet: square textures as captioned thumbnails in a grid.

Thumbnails by box filtering (any ratio, through cumulative sums), captions drawn with Pillow's
built-in font, so the bytes do not depend on the fonts of the machine.
"""

from __future__ import annotations

import math

import numpy as np


def thumbnail(image: np.ndarray, tile_px: int) -> np.ndarray:
    """(s, s, 3) uint8 -> (tile_px, tile_px, 3) uint8 by area averaging (nearest if upscaling)."""
    s = image.shape[0]
    idx = (np.arange(tile_px + 1) * s) // tile_px
    if s < tile_px:
        return image[np.minimum(idx[:-1], s - 1)][:, np.minimum(idx[:-1], s - 1)]
    # Box filter through cumulative sums: works for any ratio, not only integer ones.
    c = np.zeros((s + 1, s + 1, image.shape[2]), np.float64)
    c[1:, 1:] = image.astype(np.float64).cumsum(0).cumsum(1)
    y0, y1 = idx[:-1, None], idx[1:, None]
    x0, x1 = idx[None, :-1], idx[None, 1:]
    area = ((y1 - y0) * (x1 - x0))[..., None]
    total = c[y1, x1] - c[y0, x1] - c[y1, x0] + c[y0, x0]
    return np.clip(np.rint(total / area), 0, 255).astype(np.uint8)


def compose(tiles: list[tuple[str, np.ndarray, str]], tile_px: int, columns: int) -> np.ndarray:
    """Lay out (label, (s, s, 3) uint8 texture, caption) tiles in a grid with captions.

    Returns (h, w, 3) uint8.
    """
    from PIL import Image as PILImage
    from PIL import ImageDraw, ImageFont

    caption_px = 36
    columns = max(1, min(columns, len(tiles)))
    rows = max(1, math.ceil(len(tiles) / columns))
    sheet = PILImage.new("RGB", (columns * tile_px, rows * (tile_px + caption_px)), (24, 24, 24))
    draw = ImageDraw.Draw(sheet)
    font = ImageFont.load_default()
    for i, (label, texture, caption) in enumerate(tiles):
        x, y = (i % columns) * tile_px, (i // columns) * (tile_px + caption_px)
        sheet.paste(PILImage.fromarray(thumbnail(texture, tile_px)), (x, y))
        draw.text((x + 4, y + tile_px + 3), label, fill=(255, 255, 255), font=font)
        draw.text((x + 4, y + tile_px + 18), caption, fill=(200, 200, 200), font=font)
    return np.asarray(sheet)
