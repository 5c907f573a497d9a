"""Transcript words and their pronunciations, for the aligner.

`tokenise` turns a transcript into the words to align (noise tokens dropped); `pronounce` gives
the words pocketsphinx's dictionary (CMUdict) lacks a pronunciation, from the session's
``[speech.pronunciations]`` table (`session_pronunciation`) or eSpeak NG's letter-to-sound rules
(`visemesh.speech.espeak`); `FILLERS` are the words a speaker may barely voice.
"""

from __future__ import annotations

import re

from pipeline import InputError
from visemesh.speech.phonemes import ARPABET, normalise_word, strip_stress

# Fillers a transcript may hold that a speaker barely voices (MFA gives some a single frame).
FILLERS = frozenset({"uh", "um", "er", "ah", "eh", "hmm", "mm", "mhm", "uhm", "erm"})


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
        raise InputError(
            f"[speech.pronunciations] {word} = {given!r}: {bad or 'empty'} "
            f"not ARPAbet; use phones from {' '.join(ARPABET)}"
        )
    return phones
