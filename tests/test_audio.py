"""audio: one reader for every stage; WAV and compressed files give the same samples."""
from __future__ import annotations

import wave
from fractions import Fraction

import numpy as np
import pytest

from pipeline import InputError
from stages.audio import read_audio
from stages.encode import read_audio as read_for_encoder


def _pcm(n: int, channels: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.uniform(-0.5, 0.5, (n, channels)) * 32767).astype("<i2")


def _write_wav(path, pcm: np.ndarray, rate: int = 16000):
    with wave.open(str(path), "wb") as w:
        w.setnchannels(pcm.shape[1])
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(pcm.tobytes())
    return path


def _write_flac(path, pcm: np.ndarray, rate: int = 16000):
    import av
    layout = "mono" if pcm.shape[1] == 1 else "stereo"
    with av.open(str(path), "w", format="flac") as c:
        s = c.add_stream("flac", rate=rate, layout=layout)
        frame = av.AudioFrame.from_ndarray(np.ascontiguousarray(pcm.reshape(1, -1)), format="s16",
                                           layout=layout)
        frame.sample_rate = rate
        frame.pts = 0
        frame.time_base = Fraction(1, rate)
        for packet in s.encode(frame):
            c.mux(packet)
        for packet in s.encode(None):
            c.mux(packet)
    return path


@pytest.mark.parametrize("channels", [1, 2])
def test_wav_and_flac_decode_to_the_same_samples(tmp_path, channels):
    pcm = _pcm(8000, channels)
    a, rate_a = read_audio(_write_wav(tmp_path / "a.wav", pcm))
    b, rate_b = read_audio(_write_flac(tmp_path / "a.flac", pcm))
    assert rate_a == rate_b == 16000
    assert a.shape == b.shape == (8000, channels)
    assert np.array_equal(a, b)                       # FLAC is lossless, the scale the same
    assert np.array_equal(a, (pcm / 32768.0).astype(np.float32))


def test_the_encoder_gets_planar_audio_and_mono_for_many_channels(tmp_path):
    pcm = _pcm(4000, 4, seed=1)
    planar, rate, layout = read_for_encoder(_write_wav(tmp_path / "quad.wav", pcm))
    assert (rate, layout, planar.shape) == (16000, "mono", (1, 4000))
    np.testing.assert_allclose(planar[0], (pcm / 32768.0).mean(axis=1), atol=1e-6)
    planar, _, layout = read_for_encoder(_write_wav(tmp_path / "st.wav", pcm[:, :2]))
    assert layout == "stereo" and planar.shape == (2, 4000)


def test_a_file_without_audio_is_a_clear_error(tmp_path):
    bad = tmp_path / "speech.mp3"
    bad.write_bytes(b"ID3 but nothing else")
    with pytest.raises(InputError, match=r"speech\.mp3: cannot decode the audio .*ffmpeg"):
        read_audio(bad)
