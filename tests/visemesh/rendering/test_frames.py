"""rendering.frames: frames encoded on threads keep their bytes."""

from __future__ import annotations

import time

import numpy as np

from tests import synthetic_face as sf
from tests.visemesh.rendering.helpers import decode_png, scene_for
from visemesh.rendering.frames import encode_frame, render_encode_chunk
from visemesh.rendering.scene import render_chunk


def test_png_frames_are_lossless_srgb8_and_thread_independent(face3, tmp_path, monkeypatch):
    w = sf.sine_weights(6, 3)
    scene = scene_for(face3, samples=4)
    frames = render_chunk({"scene": scene, "weights": w})
    chunk = render_encode_chunk({"scene": scene, "weights": w})
    assert len(chunk["frames"]) == 6
    for data, frame in zip(chunk["frames"], frames):
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and b"sRGB" in data[:200]
        assert np.array_equal(decode_png(data, tmp_path), frame)  # lossless, 8-bit RGB
    serial = [encode_frame(f, "png") for f in frames]  # no encoder threads
    assert serial == chunk["frames"]


def test_exr_frames_carry_no_time_stamp():
    frame = np.linspace(0, 1, 4 * 5 * 3, dtype=np.float32).reshape(4, 5, 3)
    first = encode_frame(frame, "exr")
    time.sleep(1.1)  # the stamp, where written, has one-second steps
    assert encode_frame(frame, "exr") == first
