"""Automatic phone segmentation of a whole recording: chunks, forced alignment, fallbacks.

`segment_audio` is the method of the segment stage without a label file (`stages.segment`):
recognise the words when there is no transcript, then `align` them: a long recording is cut
between the words of a whole-recording word pass (`word_gaps`, `assign_words`), each chunk is
aligned from the narrowest beam that finds a path, and a chunk that never aligns gets its phones
spread evenly (`spread`). `chunk_warnings` says where the result is weaker than an alignment;
`contiguous` makes the phones gap-free. Phones are ``{"start_s", "end_s", "phone", "word"}``
dicts, ARPAbet without stress, ``"sil"`` for silence.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from visemesh.params_check import check_params
from visemesh.speech.lexicon import FILLERS, pronounce, tokenise
from visemesh.speech.phonemes import PHONE_SETS, SILENCE
from visemesh.speech.recogniser import (
    BEAMS,
    WORD_BEAMS,
    make_decoder,
    phone_pass,
    recognise,
    set_beam,
    word_pass,
)
from visemesh.speech.voice import RATE, VAD_FRAME_S, chunk_bounds, find_pauses, speech_frames

METHODS = ("auto", "labels", "align", "recognise")
LABEL_PHONE_SETS = ("auto",) + PHONE_SETS


@dataclass(frozen=True)
class Params:
    method: str = "auto"  # auto | labels | align | recognise
    phone_set: str = "auto"  # labels: auto | arpabet | ipa | xsampa
    max_chunk_s: float = 12.0  # longest stretch aligned in one go
    min_pause_s: float = 0.2  # a pause at least this long may split the recording
    vad_aggressiveness: int = 2  # WebRTC VAD mode 0 (lenient) - 3 (strict)

    def __post_init__(self) -> None:
        check_params(
            self,
            positive=("max_chunk_s",),
            non_negative=("min_pause_s",),
            ranges={"vad_aggressiveness": (0, 3)},  # WebRTC VAD's modes
            choices={"method": METHODS, "phone_set": LABEL_PHONE_SETS},
        )


def spread(words: list[str], lookup, start_s: float, end_s: float) -> list[dict]:
    """The fallback: the words' phones spread evenly over [start_s, end_s]."""
    seq = [(p, w) for w in words for p in (lookup(w) or "AH").split()]
    if not seq:
        return []
    step = (end_s - start_s) / len(seq)
    return [
        {"start_s": start_s + i * step, "end_s": start_s + (i + 1) * step, "phone": p, "word": w}
        for i, (p, w) in enumerate(seq)
    ]


def word_gaps(
    timed: list[tuple[str, float, float]], min_pause_s: float
) -> list[tuple[float, float]]:
    """Pauses between consecutive aligned words at least ``min_pause_s`` long, (start_s, end_s).

    Cutting there, rather than at the voice activity detector's pauses, never puts a word's
    audio in one chunk and the word in the next: a low-energy filler (``um``) that the VAD
    calls silence stays with its audio.
    """
    return [(a[2], b[1]) for a, b in zip(timed, timed[1:]) if b[1] - a[2] >= min_pause_s]


def assign_words(
    words: list[str],
    timed: list[tuple[str, float, float]] | None,
    bounds: list[tuple[float, float]],
    weights: list[float],
) -> list[list[str]]:
    """Which words each chunk holds: by the midpoint of each word's first-pass time, or
    (no first pass) in proportion to ``weights`` (the chunks' speech durations).

    A word the first pass skipped (an optional out-of-dictionary word or filler) goes with the
    word before it.
    """
    if timed is not None:
        middles, k, last = [], 0, 0.0
        for word in words:
            if k < len(timed) and timed[k][0] == word:
                last = (timed[k][1] + timed[k][2]) / 2
                k += 1
            middles.append(last)
        if k == len(timed):
            out = [[] for _ in bounds]
            for word, middle in zip(words, middles):
                index = next(
                    (i for i, (a, b) in enumerate(bounds) if a <= middle < b), len(bounds) - 1
                )
                out[index].append(word)
            return out
    total = sum(weights) or 1.0
    edges = np.round(np.cumsum([0.0] + list(weights)) / total * len(words)).astype(int)
    return [words[edges[i] : edges[i + 1]] for i in range(len(bounds))]


def align(
    pcm: np.ndarray,
    words: list[str],
    params: Params,
    speech: np.ndarray | None = None,
    added: dict[str, str] | None = None,
    decoder=None,
) -> tuple[list[dict], dict]:
    """Forced alignment of a whole recording: (phones, report).

    pcm    : (n,) int16 at 16 kHz.  words : `tokenise`d transcript.
    params : the segment stage's Params.
    speech : VAD frames (30 ms) if already computed.
    added  : pronunciations for words CMUdict lacks (`pronounce`); guessed ones may be skipped.
    decoder: a decoder from `make_decoder` to reuse (its model takes a while to load).

    A recording longer than ``max_chunk_s`` is first aligned word by word as a whole, with a
    wide beam (that pass only has to place the words, and a disfluent or hoarse stretch
    otherwise breaks it); it is then cut in the middle of the pauses between the words found,
    and each chunk is aligned words-then-phones from the narrowest beam that finds a path.
    The phone pass costs about as much per frame as the word pass and grows with the number
    of distinct states, so short chunks make it cheap.

    The report's ``warnings`` say, one line each, where the result is weaker than an alignment
    (see `chunk_warnings`); the caller passes them on (`StageContext.warn`).
    """
    added = dict(added or {})
    # Guessed pronunciations and fillers may be skipped when the strict alignment fails.
    optional = set(added) | (set(words) & FILLERS)
    if decoder is None:
        decoder = make_decoder()
    for word, phones in sorted(added.items()):
        if decoder.lookup_word(word) is None:
            decoder.add_word(word, phones, True)

    worker = None
    if len(pcm) / RATE > params.max_chunk_s and words:
        from visemesh.speech.worker import Worker

        # started first, so that its model is loaded by the time the chunks are known
        worker = Worker("visemesh.speech.alignment", {"added": added})
    try:
        return _align(pcm, words, params, speech, added, optional, decoder, worker)
    finally:
        if worker is not None:
            worker.close()


def _align(
    pcm: np.ndarray,
    words: list[str],
    params: Params,
    speech: np.ndarray | None,
    added: dict[str, str],
    optional: set[str],
    decoder,
    worker,
) -> tuple[list[dict], dict]:
    """`align` after its set-up: the word pass, the cuts, the chunks."""
    duration = len(pcm) / RATE
    bounds, groups, timed, how_split = [(0.0, duration)], [list(words)], None, "single chunk"
    warnings: list[str] = []
    if duration > params.max_chunk_s and words:
        for beam in WORD_BEAMS:
            set_beam(decoder, beam)
            # The grammar (twice the cost) only once the plain alignment failed at every beam.
            timed = word_pass(
                decoder, pcm, words, optional if beam == WORD_BEAMS[-1] else frozenset()
            )
            if timed is not None:
                break
        if timed is not None:
            bounds = chunk_bounds(
                duration, word_gaps(timed, params.min_pause_s), params.max_chunk_s
            )
            groups = assign_words(words, timed, bounds, [])
            how_split = "whole recording"
        else:
            if speech is None:
                speech = speech_frames(pcm, params.vad_aggressiveness)
            bounds = chunk_bounds(
                duration, find_pauses(speech, 0.03, params.min_pause_s), params.max_chunk_s
            )
            weights = [float(speech[int(a / 0.03) : int(b / 0.03)].sum()) for a, b in bounds]
            groups = assign_words(words, None, bounds, weights)
            how_split = "proportional split"
            warnings.append(
                f"the {duration:.2f} s recording found no word alignment as a whole at any beam, "
                f"so it was cut at the voice detector's pauses with the words shared out in "
                f"proportion to the speech in each part; the audio may not match the transcript"
            )
    pieces = [pcm[int(round(a * RATE)) : int(round(b * RATE))] for a, b in bounds]
    first = first_tries(pieces, groups, optional, added, decoder, worker)
    phones, chunks = [], []
    i = 0
    while i < len(bounds):
        start, end = bounds[i]
        group = list(groups[i])
        j = i
        result, how = first[i]
        while result is None and j + 1 < len(bounds):
            # Merge the next chunk in: its audio may hold the end of this chunk's words.
            j += 1
            end = bounds[j][1]
            group += groups[j]
            piece = pcm[int(round(start * RATE)) : int(round(end * RATE))]
            result, how = align_chunk(decoder, piece, group, optional)
        if result is None:
            result, how = spread(group, decoder.lookup_word, start, end), "spread evenly"
            result = [
                dict(p, start_s=p["start_s"] - start, end_s=p["end_s"] - start) for p in result
            ]
        phones += [dict(p, start_s=p["start_s"] + start, end_s=p["end_s"] + start) for p in result]
        row = {
            "start_s": round(start, 3),
            "end_s": round(end, 3),
            "words": len(group),
            "result": how,
        }
        # Optional words the grammar let drop out (a filler not voiced, a wrong guess).
        found = Counter(
            p["word"]
            for k, p in enumerate(result)
            if p["word"] and (k == 0 or result[k - 1]["word"] != p["word"])
        )
        skipped = list((Counter(group) - found).elements())
        if skipped and how.startswith("aligned"):
            row["skipped"] = sorted(skipped)
        chunks.append(row)
        warnings += chunk_warnings(row, group, added)
        i = j + 1
    set_beam(decoder, BEAMS[0])
    report = {"chunks": chunks, "word_pass": how_split, "warnings": warnings}
    return contiguous(phones, duration), report


def align_chunk(
    decoder, piece: np.ndarray, words: list[str], optional: set[str]
) -> tuple[list[dict] | None, str]:
    """One chunk aligned words-then-phones from the narrowest beam that finds a path:
    (phones with times from its start, how), or (None, "no path") where none does; the optional
    words may drop out at the widest beam only."""
    if not words:
        return [], "silence"
    for beam in BEAMS:
        set_beam(decoder, beam)
        result = phone_pass(decoder, piece, words, optional if beam == BEAMS[-1] else frozenset())
        if result is not None:
            return result, f"aligned (beam {beam:g})"
    return None, "no path"


def first_tries(
    pieces: list[np.ndarray],
    groups: list[list[str]],
    optional: set[str],
    added: Mapping[str, str],
    decoder,
    worker=None,
) -> list[tuple[list[dict] | None, str]]:
    """Each chunk aligned alone (`align_chunk`): every other chunk with words by ``decoder``,
    the rest at the same time by ``worker``'s decoder (a `visemesh.speech.worker.Worker` of
    this module, `chunk_aligner`; pocketsphinx holds Python's lock while it decodes, so a
    thread would not help).

    A chunk's phones depend slightly on what its decoder aligned before (the tied model's
    Gaussian selection carries over between utterances), so which decoder aligns which chunk
    is fixed by their order, whatever the machine: the same recording gives the same phones.
    Where the worker cannot answer (or there is none), a second decoder here aligns all of its
    chunks, in order, to the same result.
    """
    spoken = [i for i, group in enumerate(groups) if group]
    others = spoken[1::2]
    out: list[tuple[list[dict] | None, str]] = [([], "silence") for _ in groups]
    ids = {}
    if worker is not None:
        ids = {
            i: worker.submit({"words": groups[i], "optional": sorted(optional)}, pieces[i])
            for i in others
        }
    for i in spoken[0::2]:
        out[i] = align_chunk(decoder, pieces[i], groups[i], optional)
    if worker is not None:
        worker.wait()
    if worker is not None and all(ids[i] in worker.results for i in others):
        for i in others:
            answer = worker.results[ids[i]]
            out[i] = (answer["phones"], answer["how"])
    elif others:
        second = second_decoder(added)
        for i in others:
            out[i] = align_chunk(second, pieces[i], groups[i], optional)
    return out


def second_decoder(added: Mapping[str, str]):
    """A fresh decoder with the guessed pronunciations: `first_tries`' second."""
    decoder = make_decoder()
    for word, phones in sorted(added.items()):
        if decoder.lookup_word(word) is None:
            decoder.add_word(word, phones, True)
    return decoder


def chunk_aligner(setup: dict):
    """The worker's side of `first_tries` (`visemesh.speech.worker.serve`)."""
    decoder = second_decoder(setup["added"])

    def answer(request: dict, pcm: np.ndarray) -> dict:
        phones, how = align_chunk(decoder, pcm, request["words"], set(request["optional"]))
        return {"phones": phones, "how": how}

    return answer


def chunk_warnings(row: dict, words: list[str], added: Mapping[str, str]) -> list[str]:
    """What was weaker than an alignment in one chunk of `align`'s report, one line each.

    row   : the chunk's report row (times, result, skipped words).
    words : the chunk's transcript words.  added : the guessed pronunciations.
    A filler the grammar let drop out (``uh`` the speaker barely voiced) is no loss and no
    warning; a guessed word left out is, since its mouth shapes are missing.
    """
    where = f"chunk {row['start_s']:.2f}-{row['end_s']:.2f} s"
    out = []
    if row["result"] == "spread evenly":
        shown = " ".join(words[:6]) + (" ..." if len(words) > 6 else "")
        out.append(
            f"{where}: its {len(words)} words ({shown!r}) found no alignment at any "
            f"beam, so their phones are spread evenly over it; the audio may not match "
            f"the transcript (another take, noise, words missing or added)"
        )
    elif row["result"] == f"aligned (beam {BEAMS[-1]:g})":
        out.append(
            f"{where}: aligned only at the widest beam ({BEAMS[-1]:g}): the audio fits "
            f"the speech model badly (noise, a damaged recording or words not spoken); "
            f"check its phones"
        )
    lost = [w for w in row.get("skipped", []) if w not in FILLERS]
    for word in sorted(set(lost)):
        how = f"pronounced {added[word]!r}" if word in added else "as the dictionary has it"
        out.append(
            f"{where}: {word!r} ({how}) did not fit the audio and was left out, so its "
            f"mouth shapes are missing; give its pronunciation in "
            f"[speech.pronunciations] or check the transcript"
        )
    return out


def contiguous(phones: list[dict], duration_s: float) -> list[dict]:
    """Sorted, gap-free phones over [0, duration_s], silences merged, times rounded to 1 us."""
    out: list[dict] = []
    cursor = 0.0
    for p in sorted(phones, key=lambda p: p["start_s"]):
        start, end = max(p["start_s"], cursor), min(p["end_s"], duration_s)
        if start > cursor + 1e-6:
            _push(out, cursor, start, SILENCE, None)
        if end > start + 1e-6:
            _push(out, start, end, p["phone"], p.get("word"))
            cursor = end
    if duration_s > cursor + 1e-6:
        _push(out, cursor, duration_s, SILENCE, None)
    return out


def _push(out: list[dict], start: float, end: float, phone: str, word: str | None) -> None:
    if out and phone == SILENCE and out[-1]["phone"] == SILENCE:
        out[-1]["end_s"] = round(end, 6)
    else:
        out.append(
            {
                "start_s": round(start, 6),
                "end_s": round(end, 6),
                "phone": phone,
                "word": None if phone == SILENCE else word,
            }
        )


def segment_audio(
    pcm: np.ndarray,
    params: Params,
    transcript: str | None = None,
    pronunciations: dict | None = None,
    source: str = "the recording",
    decoders: dict | None = None,
) -> tuple[list[dict], dict]:
    """Automatic segmentation of 16 kHz mono speech: (phones, report).

    pcm        : (n,) int16 at 16 kHz.
    transcript : the words spoken, or None to recognise them first.
    source     : the recording's name, for the warnings.
    decoders   : a dict to keep the decoders in between calls (their models take 0.1 s each
                 to load), for a caller that segments many short recordings.
    Without a transcript only the stretches in which the voice activity detector hears speech
    are recognised: silence and hum give no words (the language model would otherwise find
    one), so a recording without speech is all ``"sil"``. The report's ``warnings`` (one line
    each) say where the result is weaker than asked.
    """
    speech = speech_frames(pcm, params.vad_aggressiveness)
    speech_s = float(speech.sum()) * VAD_FRAME_S
    warnings: list[str] = []
    if transcript is not None:
        words = tokenise(transcript)
        method = "align"
        if not speech.any() and words:
            warnings.append(
                f"no speech found in {source}, yet the transcript has {len(words)} "
                f"words: where they are placed is a guess; check that the recording "
                f"goes with the transcript"
            )
    else:
        duration = len(pcm) / RATE
        bounds = chunk_bounds(
            duration, find_pauses(speech, VAD_FRAME_S, params.min_pause_s), params.max_chunk_s
        )
        words = []
        if speech.any():
            recogniser = kept_decoder(decoders, with_lm=True)
            for a, b in bounds:
                if speech[int(a / VAD_FRAME_S) : int(math.ceil(b / VAD_FRAME_S))].any():
                    words += recognise(recogniser, pcm[int(a * RATE) : int(b * RATE)])
        method = "recognise+align"
        if not speech.any():
            warnings.append(f"no speech found in {source}; the face stays at rest")
        elif not words:
            warnings.append(
                f"no words recognised in {source}, though {speech_s:.2f} s of it "
                f"sounds like speech to the voice detector (noise, music or a "
                f"damaged recording?); the face stays at rest; give a transcript of "
                f"the words spoken"
            )
    decoder = kept_decoder(decoders, with_lm=False)
    added, oov = pronounce(words, decoder.lookup_word, pronunciations or {})
    for word, row in sorted(oov.items()):
        if row["source"] == "none (AH)":
            warnings.append(
                f"{word!r} is in no dictionary and eSpeak NG gives it no phones, so "
                f"it is aligned as AH; give its pronunciation in "
                f"[speech.pronunciations]"
            )
    phones, report = align(pcm, words, params, speech, added, decoder)
    report.update(
        method=method,
        words=len(words),
        out_of_dictionary=oov,
        recognised=" ".join(words) if transcript is None else None,
        warnings=warnings + report["warnings"],
    )
    return phones, report


def kept_decoder(kept: dict | None, with_lm: bool):
    """A decoder from ``kept`` (made and kept there the first time), or a new one if None."""
    if kept is None:
        return make_decoder(with_lm=with_lm)
    if with_lm not in kept:
        kept[with_lm] = make_decoder(with_lm=with_lm)
    return kept[with_lm]


if __name__ == "__main__":
    from visemesh.speech.worker import serve

    serve(chunk_aligner)
