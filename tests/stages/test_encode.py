"""encode: H.264 + AAC MP4, frame-accurate, deterministic, with clear errors for bad input."""
from __future__ import annotations

import importlib

import json
import wave
from pathlib import Path

import numpy as np
import pytest

from pipeline import InputError, StageContext
encode = importlib.import_module("stages.encode")


def write_wav(path: Path, seconds: float, rate: int = 16000) -> Path:
    t = np.arange(int(round(seconds * rate))) / rate
    pcm = (0.3 * np.sin(2 * np.pi * 440 * t) * 32767).astype("<i2")
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(pcm.tobytes())
    return path


def write_frames(folder: Path, n: int, size=(64, 48)) -> Path:
    import OpenImageIO as oiio
    folder.mkdir(parents=True, exist_ok=True)
    w, h = size
    for i in range(n):
        img = np.zeros((h, w, 3), np.uint8)
        img[..., 0] = 40 + 6 * i                 # a ramp in red identifies the frame
        img[..., 1] = 120
        out = oiio.ImageOutput.create(str(folder / f"frame_{i:05d}.png"))
        out.open(str(folder / f"frame_{i:05d}.png"), oiio.ImageSpec(w, h, 3, oiio.UINT8))
        out.write_image(img)
        out.close()
    return folder


def run_stage(tmp_path: Path, frames: Path, audio: Path, name: str) -> Path:
    out = tmp_path / name
    ctx = StageContext.for_test(encode.STAGE, out, inputs={"frames": frames, "audio": audio},
                                settings={"render.fps": 25})
    encode.run(ctx, encode.Params(preset="veryfast"))
    return out


def test_video_is_h264_aac_frame_accurate_and_deterministic(tmp_path):
    frames = write_frames(tmp_path / "frames", 20)         # 0.8 s at 25 fps
    audio = write_wav(tmp_path / "speech.wav", 0.79)        # ceil(0.79 * 25) = 20 frames
    a = run_stage(tmp_path, frames, audio, "a")
    b = run_stage(tmp_path, frames, audio, "b")
    assert (a / "video.mp4").read_bytes() == (b / "video.mp4").read_bytes()
    info = encode.probe(a / "video.mp4")
    assert info["video"]["codec"] == "h264" and info["video"]["pix_fmt"] == "yuv420p"
    assert info["audio"]["codec"] == "aac"
    assert info["video"]["frames"] == 20 and info["video"]["first_pts"] == 0
    assert info["video"]["start_s"] == 0.0 and info["audio"]["start_s"] == 0.0
    assert info["video"]["duration_s"] == pytest.approx(0.8)
    assert abs(info["audio"]["duration_s"] - 0.79) < 1 / 25
    data = (a / "video.mp4").read_bytes()
    assert data.index(b"moov") < data.index(b"mdat")        # faststart: plays while loading
    report = json.loads((a / "encode.json").read_text())
    assert report["frames"] == 20 and report["audio_rate_hz"] == 16000


def test_x264_is_given_its_features_less_avx512(tmp_path, monkeypatch):
    flags = encode.x264_cpu_flags()
    assert flags is not None, "the libx264 inside PyAV's wheel was not found"
    assert not flags & encode.X264_CPU_AVX512
    # and leaving AVX-512 out changes no byte of the stream: the same as x264's own choice
    imgs = [encode.read_frame(p) for p in encode.frame_files(write_frames(tmp_path / "f", 8))]
    encode.encode_video(tmp_path / "pinned.mp4", imgs, 25, None, 0, "mono", encode.Params())
    monkeypatch.setattr(encode, "x264_cpu_flags", lambda: None)
    encode.encode_video(tmp_path / "auto.mp4", imgs, 25, None, 0, "mono", encode.Params())
    assert (tmp_path / "pinned.mp4").read_bytes() == (tmp_path / "auto.mp4").read_bytes()


def test_decoded_frames_keep_order_and_colour(tmp_path):
    import av
    frames = write_frames(tmp_path / "frames", 10)
    out = tmp_path / "v.mp4"
    imgs = [encode.read_frame(p) for p in encode.frame_files(frames)]
    encode.encode_video(out, imgs, 25, None, 0, "mono", encode.Params(crf=10))
    with av.open(str(out)) as c:
        decoded = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(decoded) == 10
    for i, img in enumerate(decoded):
        # BT.709 in, BT.709 out: the red ramp and the green level survive within 3 levels.
        assert abs(float(img[..., 0].mean()) - (40 + 6 * i)) < 3
        assert abs(float(img[..., 1].mean()) - 120) < 3


def test_undecodable_audio_is_a_clear_error(tmp_path):
    frames = write_frames(tmp_path / "frames", 3)
    bad = tmp_path / "speech.wav"
    bad.write_bytes(b"RIFF not really a wave file")
    with pytest.raises(InputError, match=r"speech.wav: cannot decode the audio"):
        run_stage(tmp_path, frames, bad, "bad")
    assert not (tmp_path / "bad" / "video.mp4").exists()


def test_frame_count_must_match_the_audio(tmp_path):
    frames = write_frames(tmp_path / "frames", 5)
    audio = write_wav(tmp_path / "speech.wav", 2.0)
    with pytest.raises(InputError, match="needs 50 frames at 25 fps, render made 5"):
        run_stage(tmp_path, frames, audio, "short")


def test_odd_frame_size_and_missing_frames(tmp_path):
    with pytest.raises(InputError, match="yuv420p needs even sizes"):
        encode.encode_video(tmp_path / "x.mp4", [np.zeros((9, 8, 3), np.uint8)], 25, None, 0,
                            "mono", encode.Params())
    frames = write_frames(tmp_path / "frames", 3)
    (frames / "frame_00001.png").unlink()
    with pytest.raises(InputError, match="not numbered"):
        encode.frame_files(frames)
