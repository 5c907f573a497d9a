"""Audio as it arrives, for the live mode: a file played at its own rate, or a microphone.

Both yield ``(block, heard_s)``: (n,) int16 samples at 16 kHz mono (`visemesh.speech.voice.RATE`)
and the stream's time at the block's end. `file_blocks` reads the whole file first (PyAV, any
format the segment stage reads) and, with ``realtime``, hands each block out no sooner than the
moment a microphone would have: the stream's clock is the wall clock from the first block.
`microphone_blocks` reads the default (or a named) input through sounddevice (PortAudio); a
machine without PortAudio or without an input device gets a one-line `InputError` saying what
to pass instead.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pipeline import InputError
from visemesh.speech.audio import read_audio
from visemesh.speech.voice import RATE, to_pcm16

BLOCK_S = 0.01  # one recogniser frame: the smallest step the phones can move by


def file_blocks(
    path: Path, realtime: bool = True, block_s: float = BLOCK_S, clock=time.monotonic
) -> Iterator[tuple[np.ndarray, float]]:
    """The file's samples in blocks of ``block_s``; at their real rate when ``realtime``, from
    the moment the first block is taken. The file is read here, at the call."""
    pcm = to_pcm16(*read_audio(Path(path)))
    size = max(1, int(round(block_s * RATE)))
    return _play(pcm, size, realtime, clock)


def _play(pcm: np.ndarray, size: int, realtime: bool, clock) -> Iterator[tuple[np.ndarray, float]]:
    start = clock()
    for first in range(0, len(pcm), size):
        block = pcm[first : first + size]
        heard_s = (first + len(block)) / RATE
        if realtime:
            wait = start + heard_s - clock()
            if wait > 0:
                time.sleep(wait)
        yield block, heard_s


def microphone_blocks(
    device: str | int | None = None, block_s: float = BLOCK_S, stall_s: float = 2.0
) -> Iterator[tuple[np.ndarray, float]]:
    """The microphone's samples as they come; waits (and says so) while the device gives
    nothing for ``stall_s`` and goes on when it gives again. The device is checked here, at
    the call, not at the first block."""
    try:
        import sounddevice
    except OSError as exc:  # sounddevice loads PortAudio when imported
        raise InputError(
            f"no audio input: {exc} (Debian: apt-get install libportaudio2); or pass "
            f"--file speech.wav --realtime to play a recording instead"
        ) from None
    try:
        info = sounddevice.query_devices(device, kind="input")
    except (ValueError, sounddevice.PortAudioError) as exc:
        raise InputError(
            f"no microphone {'named ' + repr(device) if device is not None else 'found'}: "
            f"{exc}; pass --device NAME (python -m sounddevice lists them), or --file "
            f"speech.wav --realtime to play a recording instead"
        ) from None
    return _listen(sounddevice, info["index"], block_s, stall_s)


def _listen(sounddevice, index: int, block_s: float, stall_s: float):
    blocks: queue.Queue = queue.Queue()

    def take(data, frames, moment, status) -> None:
        blocks.put(data[:, 0].copy())

    # 16 kHz asked of the device itself: PortAudio's host layer (ALSA's plug, CoreAudio)
    # converts, as a whole stream, better than block-by-block resampling here would.
    size = max(1, int(round(block_s * RATE)))
    heard = 0
    with sounddevice.InputStream(
        device=index,
        channels=1,
        samplerate=RATE,
        dtype="int16",
        blocksize=size,
        callback=take,
    ):
        while True:
            try:
                data = blocks.get(timeout=stall_s)
            except queue.Empty:
                print("visemesh: the microphone is silent; waiting", flush=True)
                data = blocks.get()
            heard += len(data)
            yield data.astype(np.int16), heard / RATE
