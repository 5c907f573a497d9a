"""rendering.video: H.264 + AAC MP4s, deterministic, with clear errors for bad frames."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import InputError
from tests.visemesh.rendering.helpers import write_frames
from visemesh.rendering import video
from visemesh.rendering.video import (
    X264_CPU_AVX512,
    Params,
    encode_video,
    frame_files,
    read_frame,
    x264_cpu_flags,
)


def test_x264_is_given_its_features_less_avx512(tmp_path, monkeypatch):
    flags = x264_cpu_flags()
    assert flags is not None, "the libx264 inside PyAV's wheel was not found"
    assert not flags & X264_CPU_AVX512
    # and the code it runs gives x264's portable C code's bytes (asm=0). Not compared with
    # x264's own choice: that includes the AVX-512 code, whose stream differs now and then.
    imgs = [read_frame(p) for p in frame_files(write_frames(tmp_path / "f", 8))]
    encode_video(tmp_path / "pinned.mp4", imgs, 25, None, 0, "mono", Params())
    monkeypatch.setattr(video, "x264_cpu_flags", lambda: 0)
    encode_video(tmp_path / "portable.mp4", imgs, 25, None, 0, "mono", Params())
    assert (tmp_path / "pinned.mp4").read_bytes() == (tmp_path / "portable.mp4").read_bytes()


def test_decoded_frames_keep_order_and_colour(tmp_path):
    import av

    frames = write_frames(tmp_path / "frames", 10)
    out = tmp_path / "v.mp4"
    imgs = [read_frame(p) for p in frame_files(frames)]
    encode_video(out, imgs, 25, None, 0, "mono", Params(crf=10))
    with av.open(str(out)) as c:
        decoded = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(decoded) == 10
    for i, img in enumerate(decoded):
        # BT.709 in, BT.709 out: the red ramp and the green level survive within 3 levels.
        assert abs(float(img[..., 0].mean()) - (40 + 6 * i)) < 3
        assert abs(float(img[..., 1].mean()) - 120) < 3


def test_odd_frame_size_and_missing_frames(tmp_path):
    with pytest.raises(InputError, match="yuv420p needs even sizes"):
        encode_video(
            tmp_path / "x.mp4", [np.zeros((9, 8, 3), np.uint8)], 25, None, 0, "mono", Params()
        )
    frames = write_frames(tmp_path / "frames", 3)
    (frames / "frame_00001.png").unlink()
    with pytest.raises(InputError, match="not numbered"):
        frame_files(frames)
