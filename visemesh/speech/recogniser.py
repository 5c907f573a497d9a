"""pocketsphinx 5 (Huggins-Daines et al. 2006) with the en-us model and CMUdict of its wheel.

`make_decoder` and `set_beam` set up one decoder for every beam (`BEAMS`); `word_pass` and
`phone_pass` are the two passes of forced alignment of one chunk, `grammar` the JSGF grammar in
which guessed words and fillers may be skipped, and `recognise` the language model's words;
`prefix_grammar` and `phone_run_grammar` are the grammars of a text being read and of its
next phones, for the live mode (`visemesh.speech.reading`).
``pcm`` is always (n,) int16 at 16 kHz (`visemesh.speech.voice.RATE`); times are in seconds from
its first sample, on pocketsphinx's 10 ms frames (`FRAME_S`).
"""

from __future__ import annotations

import re

import numpy as np

from visemesh.speech.phonemes import ARPABET, SILENCE, to_arpabet

FRAME_S = 0.01  # pocketsphinx's frame period (frate 100)


# Beams from pocketsphinx's default (1e-48) outwards: a wider beam keeps more hypotheses alive
# through speech that fits the model badly (colds, fillers), at some cost in time.
BEAMS = (1e-48, 1e-80, 1e-120, 1e-160)


# The whole-recording word pass only places words for cutting; it starts wide because one
# stretch that fits the model badly (a cold, a slurred "probably") makes a narrow one fail,
# and a failed pass over the whole recording costs as much as a successful one.
WORD_BEAMS = BEAMS[2:]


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


def prefix_grammar(words: list[str], starts: int = 1) -> str:
    """A JSGF grammar accepting a first part of ``words`` (at least one word) in order, or of
    what follows any of the first ``starts`` of them (a reader's place is not always where it
    was thought to be)."""
    runs = " | ".join(f"( {_first_parts(words[first:])} )" for first in range(starts))
    return f"#JSGF V1.0;\ngrammar reading;\npublic <utterance> = {runs} ;\n"


def _first_parts(words: list[str]) -> str:
    # a JSGF rule body for any first part of the words: each one's successors in an optional
    body = ""
    for word in reversed(words):
        body = f"{word} [ {body} ]" if body else word
    return body


# The dictionary words standing for phones in `phone_run_grammar` (no text word has "_").
PHONE_WORD_PREFIX = "phone_"


def add_phone_words(decoder) -> None:
    """Add to the decoder's dictionary one word per ARPAbet phone, pronounced as it."""
    for phone in ARPABET:
        decoder.add_word(PHONE_WORD_PREFIX + phone.lower(), phone, True)


def phone_run_grammar(phones: list[str]) -> str:
    """A JSGF grammar accepting any run of ``phones`` in order: from any of them to any later
    one, each a word of `add_phone_words`."""
    words = [PHONE_WORD_PREFIX + phone.lower() for phone in phones]
    runs = [f"( {_first_parts(words[first:])} )" for first in range(len(words))]
    return f"#JSGF V1.0;\ngrammar run;\npublic <run> = {' | '.join(runs)} ;\n"


def spoken_prefix(
    decoder, pcm: np.ndarray, words: list[str], starts: int = 1
) -> tuple[int, int] | None:
    """Which of ``words`` the audio holds (`prefix_grammar`): (first, count), or None where no
    path is found. The words must be in the decoder's dictionary."""
    try:
        decoder.add_jsgf_string("reading", prefix_grammar(words, starts))
        decoder.activate_search("reading")
        _decode(decoder, pcm.astype("<i2").tobytes())
    except (RuntimeError, ValueError):
        return None
    if decoder.hyp() is None:
        return None
    run = [word for word, _, _ in segments(decoder)]
    first = run_start(words, run, starts)
    return None if first is None else (first, len(run))


def run_start(words: list[str], run: list[str], starts: int) -> int | None:
    """Where ``run``, a `prefix_grammar` hypothesis's words, begins in ``words``: the first of
    the ``starts`` places it may that it matches; None where none does (or it is empty)."""
    for first in range(min(starts, len(words))):
        if run and words[first : first + len(run)] == run:
            return first
    return None


def segments(decoder) -> list[tuple[str, float, float]]:
    """The words of the decoder's hypothesis, so far or final: [(word, start_s, end_s)],
    silences, fillers and a pronunciation's variant number left out."""
    # "(NULL)" marks the grammar's empty transitions (a skipped optional word): not a word.
    return [
        (re.sub(r"\(\d+\)$", "", s.word), s.start_frame * FRAME_S, (s.end_frame + 1) * FRAME_S)
        for s in decoder.seg() or []
        if not s.word.startswith(("<", "[", "+", "(NULL)"))
    ]


def _align_text_decode(decoder, raw: bytes, words: list[str]) -> bool:
    try:
        decoder.set_align_text(" ".join(words))
        _decode(decoder, raw)
    except RuntimeError:
        return False
    return decoder.hyp() is not None


def word_pass(
    decoder, pcm: np.ndarray, words: list[str], optional: set[str] = frozenset()
) -> list[tuple[str, float, float]] | None:
    """Word-level alignment: [(word, start_s, end_s)] without silences, or None.

    ``set_align_text`` first (what ``pocketsphinx align`` does, and half the cost of a
    grammar search); if that finds no path, the grammar of `grammar`, in which the words in
    ``optional`` may be skipped (those skipped are then absent from the result).
    """
    raw = pcm.astype("<i2").tobytes()
    if _align_text_decode(decoder, raw, words) or (
        optional and _fsg_decode(decoder, raw, words, optional)
    ):
        return segments(decoder)
    return None


def phone_pass(
    decoder, pcm: np.ndarray, words: list[str], optional: set[str] = frozenset()
) -> list[dict] | None:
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
            phones.append(
                {
                    "start_s": phone.start * FRAME_S,
                    "end_s": (phone.start + phone.duration) * FRAME_S,
                    "phone": label,
                    "word": None if label == SILENCE else name,
                }
            )
    return phones


def recognise(decoder, pcm: np.ndarray) -> list[str]:
    """The words pocketsphinx's language model hears in a chunk, fillers removed."""
    _decode(decoder, pcm.astype("<i2").tobytes())
    if decoder.hyp() is None:
        return []
    return [
        re.sub(r"\(\d+\)$", "", s.word)
        for s in decoder.seg()
        if not s.word.startswith(("<", "[", "+", "(NULL)"))
    ]
