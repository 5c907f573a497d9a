"""rendering.contact_sheet: thumbnails."""

from __future__ import annotations

import numpy as np

from visemesh.rendering.contact_sheet import thumbnail


def test_thumbnail_box_filters():
    img = np.zeros((8, 8, 3), np.uint8)
    img[:, 4:] = 200
    small = thumbnail(img, 2)
    assert small.shape == (2, 2, 3) and small[0, 0, 0] == 0 and small[0, 1, 0] == 200
    assert thumbnail(img, 16).shape == (16, 16, 3)
