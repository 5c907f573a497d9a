"""Audio files read once for every stage that needs them (segment, timeline, encode).

PCM WAV is read with the standard library (bit-exact, fast), anything else with PyAV (FFmpeg).
Samples come back as (n, channels) float32 in [-1, 1] with the sample rate. A file that cannot
be decoded, has no audio stream, holds no samples, a non-finite sample (NaN or infinity, from a
float WAV) or an implausible sample rate, or a WAV shorter than its header says, is an
InputError naming the file.

`check_audio` says the same about a file without decoding it all: the stages' ``check``
functions use it to refuse a bad recording before anything runs.
"""

from __future__ import annotations

import io
import wave
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import InputError

# Sample rates a recording can plausibly have: telephone speech (8 kHz) up to studio 384 kHz,
# with room either side. Outside it the header is damaged, not the recording unusual.
MIN_RATE_HZ = 1000
MAX_RATE_HZ = 768000
# A WAV header's data size of 0xFFFFFFFF means "unknown": a writer streaming to a pipe (ffmpeg)
# cannot go back to fill it in. The samples then run to the end of the file.
UNKNOWN_SIZE = 0xFFFFFFFF
# `check_audio` decodes at most this much of a compressed file: the first seconds show whether
# it decodes at all, and the cost stays under 50 ms (MP3, AAC) however long the recording.
CHECK_DECODE_S = 15.0
FIX = "export the recording again as WAV, FLAC or MP3"


@dataclass(frozen=True)
class AudioInfo:
    """What `check_audio` learned: the duration in seconds, the rate in Hz, the channels, and
    whether the duration is exact (every sample counted) or a container header's estimate."""

    duration_s: float
    rate: int
    channels: int
    exact: bool


def pcm16_wav_bytes(pcm: np.ndarray, rate: int) -> bytes:
    """A mono 16-bit PCM WAV file of (n,) int16 samples, as bytes."""
    out = io.BytesIO()
    with wave.open(out, "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(int(rate))
        w.writeframes(np.asarray(pcm, dtype="<i2").tobytes())
    return out.getvalue()


def read_audio(path: Path) -> tuple[np.ndarray, int]:
    """Decode an audio file: (samples (n, channels) float32 in [-1, 1], sample rate in Hz).

    PCM WAV is read with the standard library (bit-exact, fast); anything else with PyAV.
    Raises InputError (one line naming the file) for anything `check_samples` refuses.
    """
    path = Path(path)
    wav = _read_wav(path)
    samples, rate = wav if wav is not None else _read_av(path)
    check_samples(samples, rate, path)
    return samples, rate


def check_audio(path: Path | None, key: str = "[speech] audio") -> AudioInfo:
    """Refuse a recording the stages could not use, cheaply: InputError, one line naming it.

    path : the file, or None when the session does not name one (``key`` says which key).
    A PCM WAV is judged from its header and a few seeks (truncated, empty, bad rate; its
    integer samples are always finite); any other file is decoded for up to `CHECK_DECODE_S`
    seconds, which must decode and hold finite samples. The duration is exact where every
    sample was counted, else the container's estimate (``exact`` False).
    """
    if path is None:
        raise InputError(f"{key} is not set; name the speech recording (WAV, FLAC or MP3)")
    path = Path(path)
    try:
        with wave.open(str(path), "rb") as w:
            rate, channels, frames = w.getframerate(), w.getnchannels(), w.getnframes()
            _check_rate(rate, path)
            if w.getsampwidth() in _WAV_DTYPES:
                if frames and not _unknown_size(w):
                    # The last frame must be there: one seek, however long the file.
                    w.setpos(frames - 1)
                    if len(w.readframes(1)) < w.getsampwidth() * channels:
                        raise InputError(_truncated(path, frames, rate, _wav_frames_present(w)))
                elif _unknown_size(w):
                    frames = _wav_frames_present(w)
                if frames == 0:
                    raise InputError(f"{path}: the audio is empty (no samples); {FIX}")
                return AudioInfo(frames / rate, rate, channels, exact=True)
    except _NOT_WAV:
        pass  # not PCM WAV: let FFmpeg judge it
    except OSError as exc:
        raise InputError(f"{path}: cannot read the audio ({exc.strerror})") from None
    return _check_av(path)


def check_samples(samples: np.ndarray, rate: int, path: Path) -> None:
    """InputError naming ``path`` for no samples, a non-finite one or an implausible rate."""
    _check_rate(rate, path)
    if samples.size == 0:
        raise InputError(f"{path}: the audio is empty (no samples); {FIX}")
    finite = np.isfinite(samples)
    if not finite.all():
        first = int(np.argmin(finite.all(axis=1) if samples.ndim == 2 else finite))
        raise InputError(
            f"{path}: sample {first} (at {first / rate:.3f} s) is not a finite "
            f"number (NaN or infinity); {FIX} from the original"
        )


# --- WAV -------------------------------------------------------------------------------------

_WAV_DTYPES = {1: None, 2: "<i2", 3: None, 4: "<i4"}
# What the standard library raises for a file that is no PCM WAV it reads; RuntimeError comes
# from a chunk size pointing past the end of the file.
_NOT_WAV = (wave.Error, EOFError, RuntimeError)


def _read_wav(path: Path) -> tuple[np.ndarray, int] | None:
    """A PCM WAV's samples, or None where the file is no PCM WAV the standard library reads."""
    try:
        with wave.open(str(path), "rb") as w:
            width, channels, rate = w.getsampwidth(), w.getnchannels(), w.getframerate()
            if width not in _WAV_DTYPES:
                return None
            frames = w.getnframes()
            raw = w.readframes(frames)
            if len(raw) < frames * width * channels:
                if not _unknown_size(w):
                    raise InputError(_truncated(path, frames, rate, len(raw) // (width * channels)))
                raw = raw[: len(raw) - len(raw) % (width * channels)]
    except _NOT_WAV:
        return None
    except OSError as exc:
        raise InputError(f"{path}: cannot read the audio ({exc.strerror})") from None
    if width == 3:
        b = np.frombuffer(raw, np.uint8).reshape(-1, 3)
        ints = (
            b[:, 0].astype(np.int32)
            | (b[:, 1].astype(np.int32) << 8)
            | (b[:, 2].astype(np.int8).astype(np.int32) << 16)
        )
        data = ints / 2.0**23
    elif width == 1:
        data = (np.frombuffer(raw, np.uint8).astype(np.float64) - 128) / 128
    else:
        data = np.frombuffer(raw, _WAV_DTYPES[width]) / float(2 ** (8 * width - 1))
    return data.reshape(-1, channels).astype(np.float32), rate


def _unknown_size(w: wave.Wave_read) -> bool:
    return w.getnframes() * w.getsampwidth() * w.getnchannels() >= UNKNOWN_SIZE - 8


def _wav_frames_present(w: wave.Wave_read) -> int:
    """How many whole frames the file really holds: a binary search on whether frame k can be
    read (about 32 seeks, however long the file)."""
    size = w.getsampwidth() * w.getnchannels()
    low, high = 0, w.getnframes()  # frames [0, low) are there; frame high is not
    while low < high:
        middle = (low + high + 1) // 2
        w.setpos(middle - 1)
        if len(w.readframes(1)) == size:
            low = middle
        else:
            high = middle - 1
    return low


def _truncated(path: Path, frames: int, rate: int, present: int) -> str:
    return (
        f"{path}: truncated: the WAV header promises {frames / rate:.3f} s of audio, the "
        f"file holds {present / rate:.3f} s (an interrupted recording or copy); {FIX}"
    )


def _one_line(exc: Exception) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _check_rate(rate: int, path: Path) -> None:
    if not MIN_RATE_HZ <= rate <= MAX_RATE_HZ:
        raise InputError(
            f"{path}: sample rate {rate} Hz is implausible (expected "
            f"{MIN_RATE_HZ}-{MAX_RATE_HZ} Hz), so the header is damaged; {FIX}"
        )


# --- anything FFmpeg decodes -----------------------------------------------------------------


def _open_av(path: Path):
    import av

    if path.is_file() and path.stat().st_size == 0:
        raise InputError(f"{path}: the file is empty (0 bytes); {FIX}")
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError, ValueError) as exc:
        raise InputError(
            f"{path}: cannot decode the audio ({_one_line(exc)}); give a WAV, "
            f"FLAC or MP3 file that ffmpeg can play"
        ) from None
    if not container.streams.audio:
        container.close()
        raise InputError(f"{path}: no audio stream; give a speech recording (WAV, FLAC, MP3)")
    if container.streams.audio[0].codec_context is None:  # a codec FFmpeg has no decoder for
        container.close()
        raise InputError(
            f"{path}: its audio codec is unknown (a damaged header or an unusual format); {FIX}"
        )
    return container


def _read_av(path: Path) -> tuple[np.ndarray, int]:
    import av

    with _open_av(path) as container:
        stream = container.streams.audio[0]
        try:
            frames = [f.to_ndarray() for f in container.decode(stream)]
        except (av.error.FFmpegError, OSError, ValueError) as exc:
            raise InputError(
                f"{path}: cannot decode the audio ({_one_line(exc)}); give a "
                f"WAV, FLAC or MP3 file that ffmpeg can play"
            ) from None
        rate, channels = stream.rate, stream.channels
    if not frames:
        raise InputError(f"{path}: the audio stream is empty; record or export it again")
    return _planar(frames, channels), rate


def _planar(frames: list[np.ndarray], channels: int) -> np.ndarray:
    """Decoded frames as (n, channels) float32, integers scaled by 2 ** (bits - 1) as WAV's."""
    # Planar frames are (channels, n), packed ones (1, n * channels).
    data = np.concatenate(
        [
            f.reshape(channels, -1) if f.shape[0] == channels else f.reshape(-1, channels).T
            for f in frames
        ],
        axis=1,
    ).T
    if data.dtype.kind == "i":
        data = data / -float(np.iinfo(data.dtype).min)
    return data.astype(np.float32)


def _check_av(path: Path) -> AudioInfo:
    import av

    with _open_av(path) as container:
        stream = container.streams.audio[0]
        rate, channels = stream.rate, stream.channels
        _check_rate(rate, path)
        frames, decoded, complete = [], 0, True
        try:
            for frame in container.decode(stream):
                frames.append(frame.to_ndarray())
                decoded += frame.samples
                if decoded >= CHECK_DECODE_S * rate:
                    complete = False
                    break
        except (av.error.FFmpegError, OSError, ValueError) as exc:
            raise InputError(
                f"{path}: cannot decode the audio ({_one_line(exc)}); give a "
                f"WAV, FLAC or MP3 file that ffmpeg can play"
            ) from None
        if complete:
            duration = decoded / rate
        elif stream.duration is not None:
            duration = float(stream.duration * stream.time_base)
        elif container.duration is not None:
            duration = container.duration / av.time_base
        else:
            duration = decoded / rate
    if not frames:
        raise InputError(f"{path}: the audio stream is empty; record or export it again")
    check_samples(_planar(frames, channels), rate, path)
    return AudioInfo(max(duration, decoded / rate), rate, channels, exact=complete)
