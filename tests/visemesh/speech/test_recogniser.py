"""recogniser: the grammar in which guessed words and fillers may be skipped."""

from __future__ import annotations

from visemesh.speech.recogniser import grammar


def test_grammar_makes_fillers_and_guesses_optional():
    assert grammar(["so", "uh", "yknow"], {"uh", "yknow"}).endswith(
        "public <utterance> = so [ uh ] [ yknow ] ;\n"
    )
