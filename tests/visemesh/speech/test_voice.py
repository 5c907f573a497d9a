"""voice: conversion to 16 kHz mono, pauses and chunks."""

from __future__ import annotations

import numpy as np
import pytest

from tests.visemesh.speech.synthetic_speech import write_wav
from visemesh.speech.audio import read_audio
from visemesh.speech.voice import chunk_bounds, find_pauses, to_pcm16


def test_read_audio_and_convert_any_rate_and_channels(tmp_path):
    rng = np.random.default_rng(0)
    stereo = (rng.standard_normal((44100, 2)) * 3000).astype(np.int16)
    write_wav(tmp_path / "a.wav", stereo, 44100)
    samples, rate = read_audio(tmp_path / "a.wav")
    assert rate == 44100 and samples.shape == (44100, 2) and samples.dtype == np.float32
    pcm = to_pcm16(samples, rate)
    assert pcm.dtype == np.int16 and abs(len(pcm) - 16000) <= 1
    assert np.array_equal(pcm, to_pcm16(samples, rate))


def test_pauses_and_chunks():
    speech = np.array([1] * 10 + [0] * 10 + [1] * 10 + [0] * 3 + [1] * 10, bool)
    assert find_pauses(speech, 0.03, 0.2) == [(pytest.approx(0.3), pytest.approx(0.6))]
    assert chunk_bounds(10.0, [(2.0, 2.4), (5.0, 5.4), (8.0, 8.4)], 4.0) == [
        (0.0, 2.2),
        (2.2, 5.2),
        (5.2, 8.2),
        (8.2, 10.0),
    ]
    assert chunk_bounds(3.0, [], 1.0) == [(0.0, 3.0)]  # no pause: never cut mid-word
