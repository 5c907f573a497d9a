"""encode: H.264 + AAC MP4, frame-accurate, deterministic, with clear errors for bad input."""

from __future__ import annotations

import json
import wave
from pathlib import Path

import numpy as np
import pytest

from pipeline import InputError, StageContext
from stages import encode
from tests.visemesh.rendering.helpers import write_frames
from visemesh.rendering.video import probe


def write_wav(path: Path, seconds: float, rate: int = 16000) -> Path:
    t = np.arange(int(round(seconds * rate))) / rate
    pcm = (0.3 * np.sin(2 * np.pi * 440 * t) * 32767).astype("<i2")
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(pcm.tobytes())
    return path


def run_stage(tmp_path: Path, frames: Path, audio: Path, name: str) -> Path:
    out = tmp_path / name
    ctx = StageContext.for_test(
        encode.STAGE, out, inputs={"frames": frames, "audio": audio}, settings={"render.fps": 25}
    )
    encode.run(ctx, encode.Params(preset="veryfast"))
    return out


def test_video_is_h264_aac_frame_accurate_and_deterministic(tmp_path):
    frames = write_frames(tmp_path / "frames", 20)  # 0.8 s at 25 fps
    audio = write_wav(tmp_path / "speech.wav", 0.79)  # ceil(0.79 * 25) = 20 frames
    a = run_stage(tmp_path, frames, audio, "a")
    b = run_stage(tmp_path, frames, audio, "b")
    assert (a / "video.mp4").read_bytes() == (b / "video.mp4").read_bytes()
    info = probe(a / "video.mp4")
    assert info["video"]["codec"] == "h264" and info["video"]["pix_fmt"] == "yuv420p"
    assert info["audio"]["codec"] == "aac"
    assert info["video"]["frames"] == 20 and info["video"]["first_pts"] == 0
    assert info["video"]["start_s"] == 0.0 and info["audio"]["start_s"] == 0.0
    assert info["video"]["duration_s"] == pytest.approx(0.8)
    assert abs(info["audio"]["duration_s"] - 0.79) < 1 / 25
    data = (a / "video.mp4").read_bytes()
    assert data.index(b"moov") < data.index(b"mdat")  # faststart: plays while loading
    report = json.loads((a / "encode.json").read_text())
    assert report["frames"] == 20 and report["audio_rate_hz"] == 16000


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
