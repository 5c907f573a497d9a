"""lexicon: transcript words and pronunciations of words the dictionary lacks."""

from __future__ import annotations

import pytest

from pipeline import InputError
from visemesh.speech.lexicon import pronounce, tokenise


def test_tokenise_drops_noise_and_keeps_partials():
    assert tokenise("Uh, [noise] I wor- <laugh> well-known YKnow.") == [
        "uh",
        "i",
        "wor",
        "well",
        "known",
        "yknow",
    ]


def test_pronounce_session_table_then_espeak():
    lookup = {"hello": "HH AH L OW"}.get
    added, report = pronounce(["hello", "yknow", "zorblat"], lookup, {"Yknow": "Y UW1 N OW"})
    assert added["yknow"] == "Y UW N OW" and report["yknow"]["source"] == "session"
    assert report["zorblat"]["source"] == "espeak-ng" and "Z" in added["zorblat"].split()
    assert "hello" not in added
    with pytest.raises(InputError, match=r"\[speech.pronunciations\] yknow"):
        pronounce(["yknow"], lookup, {"yknow": "Y QQ"})
