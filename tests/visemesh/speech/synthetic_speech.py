"""Speech for the speech tests: WAV writing, eSpeak NG sentences, a phone sequence."""

from __future__ import annotations

import wave

import numpy as np

from visemesh.speech.voice import to_pcm16


def write_wav(path, samples: np.ndarray, rate: int) -> None:
    samples = samples if samples.ndim == 2 else samples[:, None]
    with wave.open(str(path), "wb") as w:
        w.setnchannels(samples.shape[1])
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(samples.astype("<i2").tobytes())


def speak(*sentences: str, pause_s: float = 0.6) -> np.ndarray:
    """eSpeak NG speech at 16 kHz, the sentences separated by ``pause_s`` of silence."""
    from visemesh.speech.espeak import synthesize

    parts = []
    for sentence in sentences:
        samples, rate = synthesize(sentence, words_per_minute=160)
        parts += [
            to_pcm16(samples.astype(np.float32) / 32768, rate),
            np.zeros(int(pause_s * 16000), np.int16),
        ]
    return np.concatenate(parts[:-1])


# "ma" then silence: sil 0-0.2, M 0.2-0.3, AA 0.3-0.6, sil 0.6-1.0
PHONES = [
    {"start_s": 0.0, "end_s": 0.2, "phone": "sil", "word": None},
    {"start_s": 0.2, "end_s": 0.3, "phone": "M", "word": "ma"},
    {"start_s": 0.3, "end_s": 0.6, "phone": "AA", "word": "ma"},
    {"start_s": 0.6, "end_s": 1.0, "phone": "sil", "word": None},
]
