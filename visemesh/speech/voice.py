"""16 kHz mono speech for the recogniser: conversion, voice activity, pauses and chunks.

`to_pcm16` turns decoded audio (`visemesh.speech.audio.read_audio`) into the 16 kHz int16 samples
the en-us acoustic model takes; `speech_frames` is the WebRTC voice activity detector's decision
per frame, `find_pauses` its runs of non-speech, and `chunk_bounds` cuts a recording in the
middle of pauses into stretches short enough to align in one go. Times are in seconds.
"""

from __future__ import annotations

import numpy as np

RATE = 16000  # the en-us acoustic model's sample rate


VAD_FRAME_S = 0.03  # the voice activity detector's frame, as `speech_frames` is called


def to_pcm16(samples: np.ndarray, rate: int) -> np.ndarray:
    """Mix to mono and resample to 16 kHz (soxr, high quality): (n,) int16.

    samples : (n,) or (n, channels) float in [-1, 1].
    """
    import soxr

    mono = samples.mean(axis=1) if samples.ndim == 2 else samples
    if rate != RATE:
        mono = soxr.resample(mono.astype(np.float64), rate, RATE, quality="HQ")
    return np.clip(np.round(mono * 32767.0), -32768, 32767).astype(np.int16)


def speech_frames(pcm: np.ndarray, aggressiveness: int = 2, frame_s: float = 0.03) -> np.ndarray:
    """WebRTC VAD decision per frame: (n_frames,) bool, frame i covers [i, i+1) * frame_s."""
    import webrtcvad

    vad = webrtcvad.Vad(int(aggressiveness))
    size = int(RATE * frame_s)
    n = len(pcm) // size
    raw = pcm[: n * size].astype("<i2").tobytes()
    return np.array(
        [vad.is_speech(raw[2 * i * size : 2 * (i + 1) * size], RATE) for i in range(n)], dtype=bool
    )


def find_pauses(
    speech: np.ndarray, frame_s: float, min_pause_s: float
) -> list[tuple[float, float]]:
    """Runs of non-speech at least ``min_pause_s`` long, as (start_s, end_s), in order."""
    pauses, start = [], None
    for i, is_speech in enumerate(np.append(speech, True)):
        if not is_speech and start is None:
            start = i
        elif is_speech and start is not None:
            if (i - start) * frame_s >= min_pause_s:
                pauses.append((start * frame_s, i * frame_s))
            start = None
    return pauses


def chunk_bounds(
    duration_s: float, pauses: list[tuple[float, float]], max_chunk_s: float
) -> list[tuple[float, float]]:
    """Split [0, duration_s] at pause middles so chunks stay under ``max_chunk_s`` if possible.

    Greedy: a chunk grows until the next pause would make it too long, then it is cut at the
    last pause seen (a chunk with no pause inside stays long rather than cut mid-word).
    """
    cuts = [(a + b) / 2 for a, b in pauses if 0 < (a + b) / 2 < duration_s]
    bounds, start, last = [], 0.0, None
    for cut in cuts:
        if cut - start > max_chunk_s and last is not None:
            bounds.append((start, last))
            start = last
        last = cut
    if duration_s - start > max_chunk_s and last is not None and last > start:
        bounds.append((start, last))
        start = last
    bounds.append((start, duration_s))
    return bounds
