"""rendering.scene: the GL rasteriser (synthetic data of the contracts' shapes)."""

from __future__ import annotations

import numpy as np
import pytest

from tests import synthetic_face as sf
from tests.visemesh.rendering.helpers import scene_for
from visemesh.rendering import gl
from visemesh.rendering.blend import active_visemes, blend_vertices
from visemesh.rendering.scene import render_chunk
from visemesh.texture.images import srgb_encode


def test_weight_one_frame_shows_that_textures_colour(face3):
    scene = scene_for(face3, samples=0)
    frames = render_chunk({"scene": scene, "weights": np.eye(3, dtype=np.float32)})
    assert len(frames) == 3 and frames[0].shape == (64, 64, 3) and frames[0].dtype == np.uint8
    centre = [f[32, 32].astype(int) for f in frames]
    assert centre[0].tolist() == [0, 0, 0] and centre[1].tolist() == [255, 255, 255]
    expect = np.round(srgb_encode(np.array([0.2, 0.5, 0.05])) * 255)
    assert np.abs(centre[2] - expect).max() <= 1
    assert frames[1][0, 0].tolist() == [0, 0, 0]  # background in the corner


def test_blend_is_in_linear_light_unless_encoded(face3):
    half = np.array([[0.5, 0.5, 0.0]], np.float32)
    linear = render_chunk({"scene": scene_for(face3, samples=0), "weights": half})[0]
    encoded = render_chunk(
        {"scene": scene_for(face3, samples=0, blend_space="encoded"), "weights": half}
    )[0]
    assert abs(int(linear[32, 32, 0]) - round(255 * float(srgb_encode(0.5)))) <= 1  # 188
    assert abs(int(encoded[32, 32, 0]) - 128) <= 1


def test_texture_row_zero_is_the_top_of_the_face():
    data = sf.face(n_visemes=1, grid=12, texture_px=16)
    tex = np.zeros((16, 16, 3), np.float32)
    tex[:8, :, 0] = 1.0  # top rows (v near 1) red
    tex[8:, :, 1] = 1.0  # bottom rows green
    data["textures"] = tex[None]
    frame = render_chunk({"scene": scene_for(data, samples=0), "weights": np.ones((1, 1))})[0]
    assert frame[16, 32].tolist() == [255, 0, 0]  # upper part of the image
    assert frame[48, 32].tolist() == [0, 255, 0]


def test_multisampling_smooths_edges_and_is_deterministic(face3):
    w = np.array([[0.0, 1.0, 0.0]], np.float32)
    hard = render_chunk({"scene": scene_for(face3, samples=0), "weights": w})[0]
    soft = render_chunk({"scene": scene_for(face3, samples=4), "weights": w})[0]

    def levels(f):
        return len(np.unique(f[..., 0]))

    assert levels(hard) == 2 and levels(soft) > 2
    again = render_chunk({"scene": scene_for(face3, samples=4), "weights": w})[0]
    assert np.array_equal(soft, again)


@pytest.mark.parametrize("samples", [0, 4])
def test_pipelined_frames_equal_one_at_a_time_rendering(face3, samples):
    """iter_frames reads frame i - 1 while frame i renders; the pixels must not change."""
    w = np.array(
        [[1, 0, 0], [0.3, 0.7, 0], [0, 0.2, 0.8], [0, 0, 1], [0.5, 0.25, 0.25]], np.float32
    )
    scene = scene_for(face3, samples=samples)
    piped = render_chunk({"scene": scene, "weights": w})
    gpu = gl.cached(scene["key"], None)  # the Scene iter_frames built
    for row, frame in zip(w, piped):
        idx, ww = active_visemes(row)
        alone = gpu.render(blend_vertices(scene["vertices"], idx, ww), scene["mvp"], idx, ww)
        assert np.array_equal(alone, frame)
    assert not np.array_equal(piped[0], piped[1])  # the frames really differ
