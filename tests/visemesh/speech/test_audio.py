"""audio: one reader for every stage; WAV and compressed files give the same samples."""

from __future__ import annotations

import wave
from fractions import Fraction

import numpy as np
import pytest

from pipeline import InputError
from visemesh.rendering.video import encoder_audio as read_for_encoder
from visemesh.speech.audio import read_audio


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
        frame = av.AudioFrame.from_ndarray(
            np.ascontiguousarray(pcm.reshape(1, -1)), format="s16", layout=layout
        )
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
    assert np.array_equal(a, b)  # FLAC is lossless, the scale the same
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


# --- check_audio: refusing a bad recording before anything runs -----------------------------


def _one_line_naming(exc: pytest.ExceptionInfo, name: str) -> str:
    message = str(exc.value)
    assert "\n" not in message and name in message
    return message


def _write_float_wav(path, samples: np.ndarray, rate: int = 16000):
    import av

    with av.open(str(path), "w", format="wav") as c:
        s = c.add_stream("pcm_f32le", rate=rate, layout="mono")
        frame = av.AudioFrame.from_ndarray(
            samples.reshape(1, -1).astype(np.float32), format="flt", layout="mono"
        )
        frame.sample_rate, frame.pts, frame.time_base = rate, 0, Fraction(1, rate)
        for packet in s.encode(frame):
            c.mux(packet)
        for packet in s.encode(None):
            c.mux(packet)
    return path


def test_check_audio_reads_a_wav_header_and_a_flac_exactly(tmp_path):
    from visemesh.speech.audio import check_audio

    pcm = _pcm(8000, 2)
    info = check_audio(_write_wav(tmp_path / "a.wav", pcm, 16000))
    assert (info.duration_s, info.rate, info.channels, info.exact) == (0.5, 16000, 2, True)
    info = check_audio(_write_flac(tmp_path / "a.flac", pcm))
    assert (info.duration_s, info.rate, info.channels, info.exact) == (0.5, 16000, 2, True)


def test_a_truncated_wav_is_refused_by_the_check_and_the_reader(tmp_path):
    from visemesh.speech.audio import check_audio

    whole = _write_wav(tmp_path / "whole.wav", _pcm(16000, 1)).read_bytes()
    cut = tmp_path / "cut.wav"
    cut.write_bytes(whole[: len(whole) // 2 + 1])  # mid-sample, as an interrupted copy
    for read in (check_audio, read_audio):
        with pytest.raises(InputError) as exc:
            read(cut)
        assert "promises 1.000 s of audio, the file holds 0.499 s" in _one_line_naming(
            exc, "cut.wav"
        )


def test_a_wav_streamed_with_an_unknown_size_is_read_to_its_end(tmp_path):
    from visemesh.speech.audio import check_audio

    data = bytearray(_write_wav(tmp_path / "a.wav", _pcm(1600, 1)).read_bytes())
    data[4:8] = data[40:44] = (0xFFFFFFFF).to_bytes(4, "little")  # as ffmpeg writes to a pipe
    (tmp_path / "piped.wav").write_bytes(bytes(data))
    assert check_audio(tmp_path / "piped.wav").duration_s == 0.1
    assert read_audio(tmp_path / "piped.wav")[0].shape == (1600, 1)


@pytest.mark.parametrize(
    "name, make, message",
    [
        ("empty.wav", lambda p: _write_wav(p, np.zeros((0, 1), "<i2")), "the audio is empty"),
        ("zero.wav", lambda p: p.write_bytes(b""), r"the file is empty \(0 bytes\)"),
        (
            "junk.wav",
            lambda p: p.write_bytes(b"RIFF\x10\x00\x00\x00WAVEjunk" * 8),
            "cannot decode the audio",
        ),
        ("rate.wav", lambda p: p.write_bytes(_rate_zero(p)), "sample rate 0 Hz is implausible"),
        (
            "nan.wav",
            lambda p: _write_float_wav(p, np.array([0.0, 0.5, np.nan, 0.1])),
            r"sample 2 \(at 0\.000 s\) is not a finite number",
        ),
    ],
)
def test_check_audio_refuses_bad_recordings_in_one_line(tmp_path, name, make, message):
    from visemesh.speech.audio import check_audio

    make(tmp_path / name)
    for read in (check_audio, read_audio):
        with pytest.raises(InputError, match=message) as exc:
            read(tmp_path / name)
        _one_line_naming(exc, name)


def _rate_zero(path) -> bytes:
    data = bytearray(_write_wav(path, _pcm(100, 1)).read_bytes())
    data[24:28] = bytes(4)  # the fmt chunk's sample rate
    return bytes(data)


def test_check_audio_says_which_key_is_unset():
    from visemesh.speech.audio import check_audio

    with pytest.raises(InputError, match=r"^\[speech\] audio is not set; name the speech"):
        check_audio(None)
