"""Filling unknown texels: pull-push, and per part."""

from __future__ import annotations

import numpy as np
import pytest

from visemesh.texture.atlas import rasterise_atlas, texel_parts
from visemesh.texture.fill import inpaint_by_part, pull_push


def test_pull_push_keeps_known_and_fills_smoothly():
    rng = np.random.default_rng(0)
    img = rng.random((40, 56, 3)).astype(np.float32)
    known = rng.random((40, 56)) < 0.2
    out = pull_push(img, known)
    assert np.array_equal(out[known], img[known])
    assert np.isfinite(out).all() and out.min() >= 0 and out.max() <= 1
    flat = np.full((40, 56, 3), 0.3, np.float32)
    assert np.allclose(pull_push(flat, known), 0.3)


def _two_part_atlas(size=64, mouth_part=1):
    """Two parts, two charts side by side: part `mouth_part` on u in [0, 0.45], part 0 (skin)
    on [0.45, 1]. Returns (raster, texel codes (p,), code per texel (size, size), 255 outside,
    column index per texel (size, size))."""
    uv = np.array(
        [[0, 0], [0.45, 0], [0.45, 1], [0, 1], [0.45, 0], [1, 0], [1, 1], [0.45, 1]], np.float32
    )
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]], np.int32)
    part = np.array([mouth_part] * 4 + [0] * 4, np.uint8)
    raster = rasterise_atlas(uv, faces, size)
    codes = texel_parts(raster, faces, part)
    code = np.full(size * size, 255, np.uint8)
    code[raster.texel] = codes
    return raster, codes, code.reshape(size, size), np.arange(size)[None, :].repeat(size, 0)


def test_inpainting_stays_within_a_part():
    """Unseen texels of a part take colour from that part's seen texels, not from the chart of
    another part packed next to it (teeth beside skin in the atlas)."""
    size = 64
    raster, codes, code, col = _two_part_atlas(size)
    texture = np.zeros((size, size, 3), np.float32)
    known = np.zeros((size, size), bool)
    known[(code == 1) & (col < 12)] = True  # part 1 seen on its left side only: white
    texture[known] = 0.9
    skin = code == 0  # part 0 (skin) seen everywhere: dark red
    known[skin] = True
    texture[skin] = (0.3, 0.05, 0.05)
    filled, done = inpaint_by_part(texture, known, raster, codes)
    hole = (code == 1) & (col >= 12)
    assert done[hole].all()
    assert np.allclose(filled[hole], 0.9, atol=1e-5)  # white, not pink
    assert np.array_equal(filled[known], texture[known])
    glob = pull_push(texture, known)
    assert np.abs(glob[hole] - 0.9).max() > 0.1  # the global fill would mix them


def test_a_part_seen_only_near_edges_takes_the_median_of_those_samples():
    """Teeth seen only in a band between the lip and the cavity: their samples are not used as
    texels, but their median (robust to the lip and cavity colours mixed in) fills the part."""
    size = 64
    raster, codes, code, col = _two_part_atlas(size)
    texture = np.zeros((size, size, 3), np.float32)
    skin = code == 0
    texture[skin] = (0.3, 0.05, 0.05)
    weak = (code == 1) & (col < 12)
    texture[weak] = 0.9
    texture[weak & (col < 3)] = (0.3, 0.05, 0.05)  # a quarter of them took the lip's colour
    filled, done = inpaint_by_part(texture, skin.copy(), raster, codes, weak)
    teeth = code == 1
    assert done[teeth].all()
    assert np.allclose(filled[teeth], 0.9, atol=1e-5)
    # Without the near-edge samples the part is left to the global fill: the lip's colour.
    _, left = inpaint_by_part(texture, skin.copy(), raster, codes)
    assert not left[teeth].any()


@pytest.mark.parametrize("mouth_part, expected", [(1, 0.9), (4, 0.03)])
def test_the_cavity_seen_beside_the_teeth_takes_its_darker_samples(mouth_part, expected):
    """A part seen only near edges, three fifths of its samples the white of the teeth beside
    it: teeth take the white, the cavity (the mouth's unlit back) the dark of the rest; the
    median of all of them had made the demo's SS cavity white and nn's lip-red."""
    size = 64
    raster, codes, code, col = _two_part_atlas(size, mouth_part)
    texture = np.zeros((size, size, 3), np.float32)
    skin = code == 0
    texture[skin] = (0.3, 0.05, 0.05)
    inside = code == mouth_part
    weak = inside & (col < 15)
    texture[weak] = 0.03
    texture[weak & (col < 9)] = 0.9
    assert 0.5 < (weak & (col < 9)).sum() / weak.sum() < 0.7
    filled, done = inpaint_by_part(texture, skin.copy(), raster, codes, weak)
    assert done[inside].all()
    assert np.allclose(filled[inside], expected, atol=1e-5)
