"""One live take: audio blocks in, cues out as they are decided, and what a recording keeps.

`run_take` drives `PhoneStream` and `LiveCues` over any source of ``(block, heard_s)`` (a file
at its real rate, a microphone: `visemesh.devices.audio_input`), calling ``on_cue`` with each
cue as it is decided and the time it was decided at. Ctrl-C ends the take as the audio's end
would: the utterance open is decoded to where it got, and the take is complete up to there.
`write_take` writes a take as a session of its own (``--record DIR``): the session's files
beside the heard audio and the take's phones as its labels, so ``visemesh run DIR`` renders
the take to video offline, with the cues `take_cues_tsv` wrote (the timeline stage's rules).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from visemesh.speech.audio import pcm16_wav_bytes
from visemesh.speech.cues import rhubarb_cues, rhubarb_tsv
from visemesh.speech.live_cues import LiveCues, final_phones
from visemesh.speech.streaming import PhoneStream
from visemesh.speech.voice import RATE

TAKE_AUDIO = "speech.wav"
TAKE_LABELS = "phones.json"
TAKE_CUES = "mouth_cues.tsv"
TAKE_LOG = "live.json"


@dataclass
class Take:
    pcm: np.ndarray  # (n,) int16 at 16 kHz: all that was heard
    phones: list[dict]  # contiguous phones over the take, as the segment stage writes them
    cues: list[dict]  # every cue sent, with "decided_s" (seconds after its first sample)
    interrupted: bool = False
    seconds: float = 0.0  # wall-clock length of the take

    @property
    def duration_s(self) -> float:
        return len(self.pcm) / RATE


def run_take(
    blocks: Iterable[tuple[np.ndarray, float]],
    table: dict[str, str],
    settle_s: float = 0.0,
    on_cue: Callable[[dict], None] = lambda cue: None,
    on_start: Callable[[float], None] = lambda start_ms: None,
    clock: Callable[[], float] = time.time,
    refine: bool = True,
    text: str | None = None,
) -> Take:
    """Recognise ``blocks`` as they come (see the module's docstring).

    on_start : called at the first block with the wall-clock time (ms since the epoch, by
               ``clock``) at which the stream's first sample was heard: the block's arrival
               less its length. A cue's ``decided_s`` counts from there, like its audio times.
    refine   : each utterance's phones from the offline method once it ends (`PhoneStream`);
    text     : what the speaker reads, if known: each utterance aligned with its words.
    """
    stream = PhoneStream(refine=refine, text=text)
    cues = LiveCues(table, settle_s)
    parts: list[np.ndarray] = []
    origin: float | None = None
    interrupted = False
    began = clock()

    def emit(new: list[dict]) -> None:
        for cue in new:
            cue["decided_s"] = round(clock() - origin, 6)
            on_cue(cue)

    try:
        for block, heard_s in blocks:
            if origin is None:
                origin = clock() - heard_s
                on_start(origin * 1000)
            parts.append(np.asarray(block, dtype=np.int16))
            stream.feed(block)
            emit(cues.update(stream.recent(), stream.heard_s, stream.speaking, stream.tail))
    except KeyboardInterrupt:
        interrupted = True
    if origin is None:
        origin = clock()
    stream.stop()
    emit(cues.update(stream.recent(), stream.heard_s, False))  # the face to rest at once
    phones = stream.finish()
    pcm = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int16)
    return Take(
        pcm=pcm,
        phones=final_phones(phones, len(pcm) / RATE),
        cues=cues.sent,
        interrupted=interrupted,
        seconds=clock() - began,
    )


def take_cues_tsv(take: Take, min_segment_frames: float, fps: float) -> str:
    """The take's mouth cues as the timeline stage writes ``mouth_cues.tsv`` from its phones."""
    return rhubarb_tsv(rhubarb_cues(take.phones, min_segment_frames / fps))


def write_wav(path: Path, pcm: np.ndarray) -> None:
    """(n,) int16 samples at 16 kHz as a WAV file."""
    Path(path).write_bytes(pcm16_wav_bytes(pcm, RATE))


def check_record_folder(folder: Path) -> None:
    """Refuse, before a take begins, a ``--record`` folder that is not new or empty."""
    folder = Path(folder)
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        from pipeline import InputError

        raise InputError(f"{folder}: not empty; --record needs a new or empty folder")


def write_take(
    folder: Path,
    take: Take,
    session_folder: Path,
    session_toml: str,
    cues_tsv: str,
    log: dict,
) -> None:
    """Write ``take`` as a session in ``folder`` (made, or empty), all or nothing.

    session_toml : the take's session.toml text (the session's, with [speech] naming the
                   take's audio and labels). cues_tsv : `take_cues_tsv`.
    The session's files are copied, not linked: the take's own files are written fresh beside
    them, and nothing written into the take (a capture taken again, say) may reach the
    session's captures. The folder appears complete or not at all (written beside it, then
    renamed).
    """
    folder = Path(folder)
    check_record_folder(folder)
    partial = folder.with_name(folder.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    skip = {folder.resolve(), partial.resolve()}
    written = {"session.toml", TAKE_AUDIO, TAKE_LABELS, TAKE_CUES, TAKE_LOG}
    top = Path(session_folder).resolve()

    def ignore(directory: str, names: list[str]) -> list[str]:
        here = Path(directory).resolve()
        return [n for n in names if (here / n).resolve() in skip or (here == top and n in written)]

    shutil.copytree(session_folder, partial, ignore=ignore)
    (partial / "session.toml").write_text(session_toml, encoding="utf-8")
    write_wav(partial / TAKE_AUDIO, take.pcm)
    (partial / TAKE_LABELS).write_text(
        json.dumps({"phones": take.phones}, indent=1) + "\n", encoding="utf-8"
    )
    (partial / TAKE_CUES).write_text(cues_tsv, encoding="utf-8")
    (partial / TAKE_LOG).write_text(json.dumps(log, indent=1) + "\n", encoding="utf-8")
    if folder.exists():
        folder.rmdir()
    os.replace(partial, folder)
