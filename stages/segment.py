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

`check` refuses, before anything runs, the input the stage would choke on: a recording that does
not decode, is empty or damaged (`visemesh.speech.audio.check_audio`), a transcript that is not UTF-8 or
has no words, labels that do not parse or do not fit the recording, and a pronunciation table
with phones that are not ARPAbet.
"""
from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import InputError, Stage, StageContext

from visemesh.speech.audio import check_audio, read_audio
from visemesh.formats import write_json
from visemesh.speech.labels import read_labels
from stages.params_check import check_params
from visemesh.speech.phonemes import ARPABET, PHONE_SETS, SILENCE, normalise_word, strip_stress, to_arpabet

VERSION = 4  # 3: compressed integer audio scaled by 2 ** (bits - 1), as WAV (stages/audio.py);
#              4: a recording without speech and without a transcript is all silence (it was
#              recognised as a word); the report lists warnings
RATE = 16000              # the en-us acoustic model's sample rate
FRAME_S = 0.01            # pocketsphinx's frame period (frate 100)
# Beams from pocketsphinx's default (1e-48) outwards: a wider beam keeps more hypotheses alive
# through speech that fits the model badly (colds, fillers), at some cost in time.
BEAMS = (1e-48, 1e-80, 1e-120, 1e-160)
# The whole-recording word pass only places words for cutting; it starts wide because one
# stretch that fits the model badly (a cold, a slurred "probably") makes a narrow one fail,
# and a failed pass over the whole recording costs as much as a successful one.
WORD_BEAMS = BEAMS[2:]
# Fillers a transcript may hold that a speaker barely voices (MFA gives some a single frame).
FILLERS = frozenset({"uh", "um", "er", "ah", "eh", "hmm", "mm", "mhm", "uhm", "erm"})
VAD_FRAME_S = 0.03        # the voice activity detector's frame, as `speech_frames` is called
METHODS = ("auto", "labels", "align", "recognise")
LABEL_PHONE_SETS = ("auto",) + PHONE_SETS


@dataclass(frozen=True)
class Params:
    method: str = "auto"              # auto | labels | align | recognise
    phone_set: str = "auto"           # labels: auto | arpabet | ipa | xsampa
    max_chunk_s: float = 12.0         # longest stretch aligned in one go
    min_pause_s: float = 0.2          # a pause at least this long may split the recording
    vad_aggressiveness: int = 2       # WebRTC VAD mode 0 (lenient) - 3 (strict)

    def __post_init__(self) -> None:
        check_params(self, positive=("max_chunk_s",), non_negative=("min_pause_s",),
                     ranges={"vad_aggressiveness": (0, 3)},      # WebRTC VAD's modes
                     choices={"method": METHODS, "phone_set": LABEL_PHONE_SETS})


# --- audio -----------------------------------------------------------------------------------

def to_pcm16(samples: np.ndarray, rate: int) -> np.ndarray:
    """Mix to mono and resample to 16 kHz (soxr, high quality): (n,) int16.

    samples : (n,) or (n, channels) float in [-1, 1].
    """
    import soxr
    mono = samples.mean(axis=1) if samples.ndim == 2 else samples
    if rate != RATE:
        mono = soxr.resample(mono.astype(np.float64), rate, RATE, quality="HQ")
    return np.clip(np.round(mono * 32767.0), -32768, 32767).astype(np.int16)


# --- splitting at pauses ---------------------------------------------------------------------

def speech_frames(pcm: np.ndarray, aggressiveness: int = 2, frame_s: float = 0.03) -> np.ndarray:
    """WebRTC VAD decision per frame: (n_frames,) bool, frame i covers [i, i+1) * frame_s."""
    import webrtcvad
    vad = webrtcvad.Vad(int(aggressiveness))
    size = int(RATE * frame_s)
    n = len(pcm) // size
    raw = pcm[:n * size].astype("<i2").tobytes()
    return np.array([vad.is_speech(raw[2 * i * size:2 * (i + 1) * size], RATE)
                     for i in range(n)], dtype=bool)


def find_pauses(speech: np.ndarray, frame_s: float, min_pause_s: float) -> list[tuple[float, float]]:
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


def chunk_bounds(duration_s: float, pauses: list[tuple[float, float]],
                 max_chunk_s: float) -> list[tuple[float, float]]:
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


# --- transcript and dictionary ---------------------------------------------------------------

def tokenise(transcript: str) -> list[str]:
    """Transcript words for alignment: lower case, bracketed noise tokens dropped.

    ``[noise]``, ``<laugh>``, ``{breath}``, ``(cough)`` carry no phones; ``wor-`` (a partial
    word) keeps its letters; a hyphenated compound becomes its parts.
    """
    words = []
    for token in transcript.split():
        if re.fullmatch(r"[\[<{(].*[\]>})]", token):
            continue
        for part in token.split("-"):
            word = normalise_word(part)
            if word and re.search(r"[a-z]", word):
                words.append(word)
    return words


def pronounce(words: list[str], lookup, table: dict) -> tuple[dict[str, str], dict[str, dict]]:
    """Pronunciations for the words the dictionary lacks.

    lookup : word -> dictionary pronunciation or None (pocketsphinx's ``lookup_word``).
    table  : the session's ``[speech.pronunciations]``, word -> "Y UW N OW" or a list.
    Returns (word -> space-separated ARPAbet to add, word -> report row {"phones", "source"}).
    """
    table = {normalise_word(k): v for k, v in (table or {}).items()}
    added, report = {}, {}
    for word in sorted(set(words)):
        if lookup(word) is not None:
            continue
        if word in table:
            phones, source = session_pronunciation(word, table[word]), "session"
        else:
            from visemesh.speech.espeak import text_to_phonemes
            phones, source = text_to_phonemes(word), "espeak-ng"
            if not phones:
                # Something to align rather than nothing: a neutral vowel, said in the report.
                phones, source = ["AH"], "none (AH)"
        added[word] = " ".join(phones)
        report[word] = {"phones": added[word], "source": source}
    return added, report


def session_pronunciation(word: str, given: str | list) -> list[str]:
    """One ``[speech.pronunciations]`` entry as ARPAbet phones without stress.

    given : "Y UW1 N OW" or ["Y", "UW1", "N", "OW"]. InputError when empty or not ARPAbet.
    """
    phones = given.split() if isinstance(given, str) else list(given)
    phones = [strip_stress(str(p).upper()) for p in phones]
    bad = [p for p in phones if p not in ARPABET]
    if bad or not phones:
        raise InputError(f"[speech.pronunciations] {word} = {given!r}: {bad or 'empty'} "
                         f"not ARPAbet; use phones from {' '.join(ARPABET)}")
    return phones


# --- pocketsphinx ----------------------------------------------------------------------------

def make_decoder(with_lm: bool = False, beam: float = BEAMS[0]):
    """A pocketsphinx decoder for the bundled en-us model, quiet, set up as ``pocketsphinx
    align`` does (no bestpath rescoring, which only suits LM search)."""
    from pocketsphinx import Decoder
    kwargs = dict(loglevel="FATAL", beam=beam, pbeam=beam, wbeam=min(1.0, beam * 1e20))
    if not with_lm:
        kwargs.update(lm=None, bestpath=False)
    return Decoder(**kwargs)


def set_beam(decoder, beam: float) -> None:
    """Change the beams of the searches the decoder builds from now on.

    Alignment and grammar searches read the beams from the config when they are created
    (``set_align_text``, ``add_jsgf_string``), so one loaded model serves every beam; loading a
    decoder per beam cost more than a short chunk's alignment.
    """
    decoder.config["beam"] = beam
    decoder.config["pbeam"] = beam
    decoder.config["wbeam"] = min(1.0, beam * 1e20)


def _decode(decoder, raw: bytes) -> None:
    decoder.start_utt()
    decoder.process_raw(raw, full_utt=True)
    decoder.end_utt()


def grammar(words: list[str], optional: set[str]) -> str:
    """A JSGF grammar accepting the words in order, those in ``optional`` may be skipped.

    pocketsphinx's FSG search inserts optional silences and fillers between words; unlike
    ``set_align_text`` it lets a badly guessed out-of-dictionary word, or a filler the
    transcript holds but the speaker barely voiced, drop out.
    """
    body = " ".join(f"[ {w} ]" if w in optional else w for w in words)
    return f"#JSGF V1.0;\ngrammar transcript;\npublic <utterance> = {body} ;\n"


def _fsg_decode(decoder, raw: bytes, words: list[str], optional: set[str]) -> bool:
    try:
        decoder.add_jsgf_string("transcript", grammar(words, optional))
        decoder.activate_search("transcript")
        _decode(decoder, raw)
    except (RuntimeError, ValueError):
        return False
    return decoder.hyp() is not None


def _segments(decoder) -> list[tuple[str, float, float]]:
    # "(NULL)" marks the grammar's empty transitions (a skipped optional word): not a word.
    return [(re.sub(r"\(\d+\)$", "", s.word), s.start_frame * FRAME_S,
             (s.end_frame + 1) * FRAME_S) for s in decoder.seg()
            if not s.word.startswith(("<", "[", "+", "(NULL)"))]


def _align_text_decode(decoder, raw: bytes, words: list[str]) -> bool:
    try:
        decoder.set_align_text(" ".join(words))
        _decode(decoder, raw)
    except RuntimeError:
        return False
    return decoder.hyp() is not None


def word_pass(decoder, pcm: np.ndarray, words: list[str],
              optional: set[str] = frozenset()) -> list[tuple[str, float, float]] | None:
    """Word-level alignment: [(word, start_s, end_s)] without silences, or None.

    ``set_align_text`` first (what ``pocketsphinx align`` does, and half the cost of a
    grammar search); if that finds no path, the grammar of `grammar`, in which the words in
    ``optional`` may be skipped (those skipped are then absent from the result).
    """
    raw = pcm.astype("<i2").tobytes()
    if _align_text_decode(decoder, raw, words) or (
            optional and _fsg_decode(decoder, raw, words, optional)):
        return _segments(decoder)
    return None


def phone_pass(decoder, pcm: np.ndarray, words: list[str],
               optional: set[str] = frozenset()) -> list[dict] | None:
    """Words-then-phones forced alignment of one chunk: phones with times from 0, or None.

    First pass: `word_pass`. Second pass: phones and states within the words found
    (``set_alignment``), which pocketsphinx only sets up after ``set_align_text``; so when the
    grammar had to skip words, the words it kept are aligned once more that way.
    """
    raw = pcm.astype("<i2").tobytes()
    timed = word_pass(decoder, pcm, words, optional)
    if not timed:
        return None
    spoken = [w for w, _, _ in timed]
    if spoken != list(words) and not _align_text_decode(decoder, raw, spoken):
        return None
    try:
        decoder.set_alignment()
        _decode(decoder, raw)
        alignment = decoder.get_alignment()
    except RuntimeError:
        return None
    if alignment is None:
        return None
    phones = []
    for word in alignment.words():
        name = re.sub(r"\(\d+\)$", "", word.name)
        filler = name.startswith(("<", "[", "+"))
        for phone in word:
            # The model's noise phones (+NSN+, +SPN+) are no ARPAbet phone: silence too.
            label = SILENCE if filler else (to_arpabet(phone.name) or SILENCE)
            phones.append({"start_s": phone.start * FRAME_S,
                           "end_s": (phone.start + phone.duration) * FRAME_S,
                           "phone": label,
                           "word": None if label == SILENCE else name})
    return phones


def recognise(decoder, pcm: np.ndarray) -> list[str]:
    """The words pocketsphinx's language model hears in a chunk, fillers removed."""
    _decode(decoder, pcm.astype("<i2").tobytes())
    if decoder.hyp() is None:
        return []
    return [re.sub(r"\(\d+\)$", "", s.word) for s in decoder.seg()
            if not s.word.startswith(("<", "[", "+", "(NULL)"))]


def spread(words: list[str], lookup, start_s: float, end_s: float) -> list[dict]:
    """The fallback: the words' phones spread evenly over [start_s, end_s]."""
    seq = [(p, w) for w in words for p in (lookup(w) or "AH").split()]
    if not seq:
        return []
    step = (end_s - start_s) / len(seq)
    return [{"start_s": start_s + i * step, "end_s": start_s + (i + 1) * step, "phone": p,
             "word": w} for i, (p, w) in enumerate(seq)]


def word_gaps(timed: list[tuple[str, float, float]],
              min_pause_s: float) -> list[tuple[float, float]]:
    """Pauses between consecutive aligned words at least ``min_pause_s`` long, (start_s, end_s).

    Cutting there, rather than at the voice activity detector's pauses, never puts a word's
    audio in one chunk and the word in the next: a low-energy filler (``um``) that the VAD
    calls silence stays with its audio.
    """
    return [(a[2], b[1]) for a, b in zip(timed, timed[1:]) if b[1] - a[2] >= min_pause_s]


def assign_words(words: list[str], timed: list[tuple[str, float, float]] | None,
                 bounds: list[tuple[float, float]], weights: list[float]) -> list[list[str]]:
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
                index = next((i for i, (a, b) in enumerate(bounds) if a <= middle < b),
                             len(bounds) - 1)
                out[index].append(word)
            return out
    total = sum(weights) or 1.0
    edges = np.round(np.cumsum([0.0] + list(weights)) / total * len(words)).astype(int)
    return [words[edges[i]:edges[i + 1]] for i in range(len(bounds))]


def align(pcm: np.ndarray, words: list[str], params: Params,
          speech: np.ndarray | None = None,
          added: dict[str, str] | None = None, decoder=None) -> tuple[list[dict], dict]:
    """Forced alignment of a whole recording: (phones, report).

    pcm    : (n,) int16 at 16 kHz.  words : `tokenise`d transcript.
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

    duration = len(pcm) / RATE
    bounds, groups, timed, how_split = [(0.0, duration)], [list(words)], None, "single chunk"
    warnings: list[str] = []
    if duration > params.max_chunk_s and words:
        for beam in WORD_BEAMS:
            set_beam(decoder, beam)
            # The grammar (twice the cost) only once the plain alignment failed at every beam.
            timed = word_pass(decoder, pcm, words,
                              optional if beam == WORD_BEAMS[-1] else frozenset())
            if timed is not None:
                break
        if timed is not None:
            bounds = chunk_bounds(duration, word_gaps(timed, params.min_pause_s),
                                  params.max_chunk_s)
            groups = assign_words(words, timed, bounds, [])
            how_split = "whole recording"
        else:
            if speech is None:
                speech = speech_frames(pcm, params.vad_aggressiveness)
            bounds = chunk_bounds(duration, find_pauses(speech, 0.03, params.min_pause_s),
                                  params.max_chunk_s)
            weights = [float(speech[int(a / 0.03):int(b / 0.03)].sum()) for a, b in bounds]
            groups = assign_words(words, None, bounds, weights)
            how_split = "proportional split"
            warnings.append(
                f"the {duration:.2f} s recording found no word alignment as a whole at any beam, "
                f"so it was cut at the voice detector's pauses with the words shared out in "
                f"proportion to the speech in each part; the audio may not match the transcript")
    phones, chunks = [], []
    i = 0
    while i < len(bounds):
        start, end = bounds[i]
        group = list(groups[i])
        j = i
        result, how = None, "silence"
        while True:
            if not group:
                result, how = [], "silence"
                break
            piece = pcm[int(round(start * RATE)):int(round(end * RATE))]
            for beam in BEAMS:
                set_beam(decoder, beam)
                result = phone_pass(decoder, piece, group,
                                    optional if beam == BEAMS[-1] else frozenset())
                if result is not None:
                    how = f"aligned (beam {beam:g})"
                    break
            if result is not None or j + 1 >= len(bounds):
                break
            # Merge the next chunk in: its audio may hold the end of this chunk's words.
            j += 1
            end = bounds[j][1]
            group += groups[j]
        if result is None:
            result, how = spread(group, decoder.lookup_word, start, end), "spread evenly"
            result = [dict(p, start_s=p["start_s"] - start, end_s=p["end_s"] - start)
                      for p in result]
        phones += [dict(p, start_s=p["start_s"] + start, end_s=p["end_s"] + start) for p in result]
        row = {"start_s": round(start, 3), "end_s": round(end, 3), "words": len(group),
               "result": how}
        # Optional words the grammar let drop out (a filler not voiced, a wrong guess).
        found = Counter(p["word"] for k, p in enumerate(result)
                        if p["word"] and (k == 0 or result[k - 1]["word"] != p["word"]))
        skipped = list((Counter(group) - found).elements())
        if skipped and how.startswith("aligned"):
            row["skipped"] = sorted(skipped)
        chunks.append(row)
        warnings += chunk_warnings(row, group, added)
        i = j + 1
    set_beam(decoder, BEAMS[0])
    report = {"chunks": chunks, "word_pass": how_split, "warnings": warnings}
    return contiguous(phones, duration), report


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
        out.append(f"{where}: its {len(words)} words ({shown!r}) found no alignment at any "
                   f"beam, so their phones are spread evenly over it; the audio may not match "
                   f"the transcript (another take, noise, words missing or added)")
    elif row["result"] == f"aligned (beam {BEAMS[-1]:g})":
        out.append(f"{where}: aligned only at the widest beam ({BEAMS[-1]:g}): the audio fits "
                   f"the speech model badly (noise, a damaged recording or words not spoken); "
                   f"check its phones")
    lost = [w for w in row.get("skipped", []) if w not in FILLERS]
    for word in sorted(set(lost)):
        how = f"pronounced {added[word]!r}" if word in added else "as the dictionary has it"
        out.append(f"{where}: {word!r} ({how}) did not fit the audio and was left out, so its "
                   f"mouth shapes are missing; give its pronunciation in "
                   f"[speech.pronunciations] or check the transcript")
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
        out.append({"start_s": round(start, 6), "end_s": round(end, 6), "phone": phone,
                    "word": None if phone == SILENCE else word})


def segment_audio(pcm: np.ndarray, params: Params, transcript: str | None = None,
                  pronunciations: dict | None = None,
                  source: str = "the recording") -> tuple[list[dict], dict]:
    """Automatic segmentation of 16 kHz mono speech: (phones, report).

    pcm        : (n,) int16 at 16 kHz.
    transcript : the words spoken, or None to recognise them first.
    source     : the recording's name, for the warnings.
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
            warnings.append(f"no speech found in {source}, yet the transcript has {len(words)} "
                            f"words: where they are placed is a guess; check that the recording "
                            f"goes with the transcript")
    else:
        duration = len(pcm) / RATE
        bounds = chunk_bounds(duration, find_pauses(speech, VAD_FRAME_S, params.min_pause_s),
                              params.max_chunk_s)
        words = []
        if speech.any():
            recogniser = make_decoder(with_lm=True)
            for a, b in bounds:
                if speech[int(a / VAD_FRAME_S):int(math.ceil(b / VAD_FRAME_S))].any():
                    words += recognise(recogniser, pcm[int(a * RATE):int(b * RATE)])
        method = "recognise+align"
        if not speech.any():
            warnings.append(f"no speech found in {source}; the face stays at rest")
        elif not words:
            warnings.append(f"no words recognised in {source}, though {speech_s:.2f} s of it "
                            f"sounds like speech to the voice detector (noise, music or a "
                            f"damaged recording?); the face stays at rest; give a transcript of "
                            f"the words spoken")
    decoder = make_decoder()
    added, oov = pronounce(words, decoder.lookup_word, pronunciations or {})
    for word, row in sorted(oov.items()):
        if row["source"] == "none (AH)":
            warnings.append(f"{word!r} is in no dictionary and eSpeak NG gives it no phones, so "
                            f"it is aligned as AH; give its pronunciation in "
                            f"[speech.pronunciations]")
    phones, report = align(pcm, words, params, speech, added, decoder)
    report.update(method=method, words=len(words), out_of_dictionary=oov,
                  recognised=" ".join(words) if transcript is None else None,
                  warnings=warnings + report["warnings"])
    return phones, report


# --- the stage -------------------------------------------------------------------------------

def chosen_method(method: str, labels: Any, transcript: Any) -> str:
    """The method ``auto`` stands for: labels if given, else align with a transcript, else
    recognise; InputError when the method asked for lacks its file."""
    if method == "auto":
        return "labels" if labels else "align" if transcript else "recognise"
    if method == "labels" and not labels:
        raise InputError("segment: method = labels, but [speech] labels is not set; name "
                         "a TextGrid, Audacity, HTK or JSON label file")
    if method == "align" and not transcript:
        raise InputError("segment: method = align, but [speech] transcript is not set; "
                         "name a text file with the words spoken")
    return method


def read_transcript(path: Path) -> str:
    """A transcript's text; InputError (naming it) unless it is UTF-8 text with words."""
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except OSError as exc:
        raise InputError(f"{path}: cannot read the transcript ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: the transcript is not UTF-8 text (byte {exc.start}: "
                         f"{exc.object[exc.start:exc.start + 1]!r}); save it as UTF-8") from None
    if "\x00" in text:
        raise InputError(f"{path}: the transcript holds NUL bytes (UTF-16, or no text at "
                         f"all); save it as UTF-8 text")
    if not tokenise(text):
        raise InputError(f"{path}: the transcript has no words; write the words spoken, or "
                         f"remove the transcript key to recognise them")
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
    report = {"audio": {"duration_s": round(duration, 6), "sample_rate": rate,
                        "channels": int(samples.shape[1])}}
    if method == "labels":
        phones = read_labels(labels, duration, params.phone_set)
        report.update(method="labels", labels=Path(labels).name, warnings=[])
    else:
        transcript = read_transcript(transcript_path) if method == "align" else None
        pronunciations = dict(ctx.setting("speech.pronunciations") or {})
        pcm = to_pcm16(samples, rate)
        # The file's name, not its path: the report is the same wherever the session lies.
        phones, auto = segment_audio(pcm, params, transcript, pronunciations,
                                     source=Path(audio_path).name)
        # Times were computed at 16 kHz; rescale the end onto the original duration.
        phones = contiguous(phones, duration)
        report.update(auto)
        for word, row in sorted(auto["out_of_dictionary"].items()):
            ctx.log.info("%r not in the dictionary: %s from %s", word, row["phones"], row["source"])
    for line in report["warnings"]:
        ctx.warn(line)
    report["phones"] = len(phones)
    write_json(ctx.output("phones"), phones)
    write_json(ctx.output("report"), report)
    ctx.log.info("%s: %d phones over %.2f s", report["method"], len(phones), duration)


STAGE = Stage(
    name="segment", version=VERSION, params=Params, run=run,
    inputs={"audio": "session:speech.audio", "transcript": "session:speech.transcript",
            "labels": "session:speech.labels"},
    outputs={"phones": "phones.json", "report": "segment.json"},
    settings=("speech.pronunciations",),
    publish={"phones": "phones.json"},
    tools=("pocketsphinx", "soxr", "webrtcvad-wheels", "espeakng-loader", "praatio"),
    check=check,
)
