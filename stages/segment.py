"""Phone segmentation of the speech: from manual labels, or automatically with pocketsphinx.

Inputs:  audio       session:speech.audio, anything PyAV decodes (WAV read directly), any
                     sample rate and channel count
         transcript  session:speech.transcript, optional UTF-8 text: enables forced alignment
         labels      session:speech.labels, optional manual segmentation (`visemesh.speech.labels`)
Outputs: phones      phones.json: contiguous ``[{"start_s", "end_s", "phone", "word"}]``
                     covering the audio, ARPAbet without stress, ``"sil"`` for silence
         report      segment.json: the method used, audio duration and format, chunks,
                     out-of-dictionary words and where their pronunciation came from

Method. The paper segmented by hand and named automatic segmentation as the missing piece;
this stage does both, picking the first that applies (``method="auto"``):

1. ``labels``: a manual segmentation, checked and mapped to ARPAbet.
2. ``align``: forced alignment with pocketsphinx 5 (Huggins-Daines et al. 2006, the en-us
   continuous model and CMUdict that ship in its wheel). The audio is converted to 16 kHz
   mono (soxr). A recording longer than ``max_chunk_s`` is first aligned word by word as a
   whole with a wide beam (``set_align_text``; a disfluent or hoarse stretch breaks a narrow
   one), then cut in the middle of the pauses between the words found, so a cut never falls
   inside a word and every chunk holds exactly its words; where even that pass fails, the
   WebRTC voice activity detector's pauses and a proportional share of the words are used.
   Each chunk is aligned words-then-phones (``set_align_text`` then ``set_alignment``) from
   pocketsphinx's default beam, widened only for a chunk that finds no path; one decoder
   serves every beam and chunk. At the widest beam the out-of-dictionary words and fillers
   (``uh``, ``um``) become optional, so one the speaker barely voiced cannot sink a chunk;
   a chunk that still fails is merged with the next. Words missing from CMUdict take their
   pronunciation from the session's ``[speech.pronunciations]`` table or from eSpeak NG's
   letter-to-sound rules (`visemesh.speech.espeak`) and are listed in the report. Bracketed tokens
   (``[noise]``, ``<laugh>``) are dropped; a partial word (``wor-``) is aligned by its letters.
3. ``recognise``: without a transcript, each stretch between the VAD's pauses (at most
   ``max_chunk_s``) is recognised with the en-us language model and the hypothesis is then
   aligned as in 2; the report's ``recognised`` holds the words.
If nothing aligns, phones are spread evenly over the speech of the chunk: the stage never fails
on a hard recording, but it never falls back silently either. Each weaker result is one line in
the report's ``warnings`` and a `StageContext.warn` (``--strict`` fails the node): a chunk spread
evenly or aligned only at the widest beam (noise, a damaged recording or another take), a
transcript word left out, a recording without speech (without a transcript nothing is then
recognised: the phones are all ``"sil"`` and the face stays at rest) or one in which nothing
was recognised.

The automatic methods are `visemesh.speech.alignment.segment_audio`, on the pocketsphinx passes of
`visemesh.speech.recogniser`, the pauses and chunks of `visemesh.speech.voice` and the words and
pronunciations of `visemesh.speech.lexicon`.

`check` refuses, before anything runs, the input the stage would choke on: a recording that does
not decode, is empty or damaged (`visemesh.speech.audio.check_audio`), a transcript that is not
UTF-8 or has no words, labels that do not parse or do not fit the recording, and a pronunciation
table with phones that are not ARPAbet.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from pipeline import InputError, Stage, StageContext
from visemesh.artefacts import write_phones
from visemesh.formats import write_json
from visemesh.speech.alignment import Params, contiguous, segment_audio
from visemesh.speech.audio import check_audio, read_audio
from visemesh.speech.labels import read_labels
from visemesh.speech.lexicon import session_pronunciation, tokenise
from visemesh.speech.voice import to_pcm16

VERSION = 5  # bump when the same inputs and params would give other bytes


def chosen_method(method: str, labels: Any, transcript: Any) -> str:
    """The method ``auto`` stands for: labels if given, else align with a transcript, else
    recognise; InputError when the method asked for lacks its file."""
    if method == "auto":
        return "labels" if labels else "align" if transcript else "recognise"
    if method == "labels" and not labels:
        raise InputError(
            "segment: method = labels, but [speech] labels is not set; name "
            "a TextGrid, Audacity, HTK or JSON label file"
        )
    if method == "align" and not transcript:
        raise InputError(
            "segment: method = align, but [speech] transcript is not set; "
            "name a text file with the words spoken"
        )
    return method


def read_transcript(path: Path) -> str:
    """A transcript's text; InputError (naming it) unless it is UTF-8 text with words."""
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except OSError as exc:
        raise InputError(f"{path}: cannot read the transcript ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise InputError(
            f"{path}: the transcript is not UTF-8 text (byte {exc.start}: "
            f"{exc.object[exc.start : exc.start + 1]!r}); save it as UTF-8"
        ) from None
    if "\x00" in text:
        raise InputError(
            f"{path}: the transcript holds NUL bytes (UTF-16, or no text at "
            f"all); save it as UTF-8 text"
        )
    if not tokenise(text):
        raise InputError(
            f"{path}: the transcript has no words; write the words spoken, or "
            f"remove the transcript key to recognise them"
        )
    return text


def check(inputs: Mapping[str, Any], setting: Callable[[str], Any], params: Params) -> None:
    """Refuse, before anything runs, what `run` would choke on (see the module docstring).

    Reads the recording's header (a compressed one's first seconds), the transcript and the
    labels only where the method uses them, as `run` does.
    """
    audio = check_audio(inputs.get("audio"))
    labels, transcript = inputs.get("labels"), inputs.get("transcript")
    method = chosen_method(params.method, labels, transcript)
    if method == "labels":
        # A compressed file's duration beyond its first seconds is the header's estimate: the
        # labels are then only parsed here, and run checks them against the decoded length.
        read_labels(labels, audio.duration_s if audio.exact else None, params.phone_set)
        return
    if method == "align":
        read_transcript(transcript)
    for word, given in sorted(dict(setting("speech.pronunciations") or {}).items()):
        session_pronunciation(word, given)


def run(ctx: StageContext, params: Params) -> None:
    audio_path = ctx.input("audio")
    samples, rate = read_audio(audio_path)
    duration = len(samples) / rate
    labels, transcript_path = ctx.input("labels"), ctx.input("transcript")
    method = chosen_method(params.method, labels, transcript_path)
    report = {
        "audio": {
            "duration_s": round(duration, 6),
            "sample_rate": rate,
            "channels": int(samples.shape[1]),
        }
    }
    if method == "labels":
        phones = read_labels(labels, duration, params.phone_set)
        report.update(method="labels", labels=Path(labels).name, warnings=[])
    else:
        transcript = read_transcript(transcript_path) if method == "align" else None
        pronunciations = dict(ctx.setting("speech.pronunciations") or {})
        pcm = to_pcm16(samples, rate)
        # The file's name, not its path: the report is the same wherever the session lies.
        phones, auto = segment_audio(
            pcm, params, transcript, pronunciations, source=Path(audio_path).name
        )
        # Times were computed at 16 kHz; rescale the end onto the original duration.
        phones = contiguous(phones, duration)
        report.update(auto)
        for word, row in sorted(auto["out_of_dictionary"].items()):
            ctx.log.info("%r not in the dictionary: %s from %s", word, row["phones"], row["source"])
    for line in report["warnings"]:
        ctx.warn(line)
    report["phones"] = len(phones)
    write_phones(ctx.output("phones"), phones)
    write_json(ctx.output("report"), report)
    ctx.log.info("%s: %d phones over %.2f s", report["method"], len(phones), duration)


STAGE = Stage(
    name="segment",
    version=VERSION,
    params=Params,
    run=run,
    inputs={
        "audio": "session:speech.audio",
        "transcript": "session:speech.transcript",
        "labels": "session:speech.labels",
    },
    outputs={"phones": "phones.json", "report": "segment.json"},
    settings=("speech.pronunciations",),
    publish={"phones": "phones.json"},
    tools=("pocketsphinx", "soxr", "webrtcvad-wheels", "espeakng-loader", "praatio"),
    check=check,
)
