"""Audio files read once for every stage that needs them (segment, timeline, encode).

PCM WAV is read with the standard library (bit-exact, fast), anything else with PyAV (FFmpeg).
Samples come back as (n, channels) float32 in [-1, 1] with the sample rate; a file that cannot
be decoded, has no audio stream or an empty one is an InputError naming the file.
"""
from __future__ import annotations

import wave
from pathlib import Path

import numpy as np

from pipeline import InputError


def read_audio(path: Path) -> tuple[np.ndarray, int]:
    """Decode an audio file: (samples (n, channels) float32 in [-1, 1], sample rate in Hz).

    PCM WAV is read with the standard library (bit-exact, fast); anything else with PyAV.
    """
    path = Path(path)
    try:
        with wave.open(str(path), "rb") as w:
            width, channels, rate = w.getsampwidth(), w.getnchannels(), w.getframerate()
            raw = w.readframes(w.getnframes())
        if width == 3:
            b = np.frombuffer(raw, np.uint8).reshape(-1, 3)
            ints = (b[:, 0].astype(np.int32) | (b[:, 1].astype(np.int32) << 8)
                    | (b[:, 2].astype(np.int8).astype(np.int32) << 16))
            data = ints / 2.0 ** 23
        elif width == 1:
            data = (np.frombuffer(raw, np.uint8).astype(np.float64) - 128) / 128
        else:
            dtype = {2: "<i2", 4: "<i4"}[width]
            data = np.frombuffer(raw, dtype) / float(2 ** (8 * width - 1))
        return data.reshape(-1, channels).astype(np.float32), rate
    except (wave.Error, EOFError, KeyError):
        pass                                    # not PCM WAV: let FFmpeg decode it
    except OSError as exc:
        raise InputError(f"{path}: cannot read the audio ({exc.strerror})") from None
    return _read_av(path)


def _read_av(path: Path) -> tuple[np.ndarray, int]:
    import av
    try:
        with av.open(str(path)) as container:
            if not container.streams.audio:
                raise InputError(f"{path}: no audio stream; give a speech recording (WAV, FLAC, "
                                 f"MP3)")
            stream = container.streams.audio[0]
            frames = [f.to_ndarray() for f in container.decode(stream)]
            rate, channels = stream.rate, stream.channels
    except InputError:
        raise
    except (av.error.FFmpegError, OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot decode the audio ({exc}); give a WAV, FLAC or MP3 "
                         f"file that ffmpeg can play") from None
    if not frames:
        raise InputError(f"{path}: the audio stream is empty; record or export it again")
    # Planar frames are (channels, n), packed ones (1, n * channels).
    data = np.concatenate([f.reshape(channels, -1) if f.shape[0] == channels
                           else f.reshape(-1, channels).T for f in frames], axis=1).T
    if data.dtype.kind == "i":
        data = data / -float(np.iinfo(data.dtype).min)      # as the WAV path: 2 ** (bits - 1)
    return data.astype(np.float32), rate
