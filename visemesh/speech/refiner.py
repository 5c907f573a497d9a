"""The live mode's second opinion: each finished utterance segmented as the offline stage does.

The phone decoder that drives the live face has no words to lean on; once an utterance ends,
`Refiner` hands its audio to a worker process that recognises its words with the language model
and aligns their phones (`visemesh.speech.alignment.segment_audio`, the segment stage's method
without a transcript), and the take keeps those phones instead. The worker is a process of its
own (`visemesh.speech.worker`), so the live loop never waits for it and the two use both
cores; utterances are done in the order they were heard, so the same stream gives the same
phones, and a take interrupted keeps what was done.

With a text the speaker reads (``text``), each utterance is aligned with the words of the text
it holds, as the segment stage aligns a transcript: which words those are is decoded under a
grammar of every first part of the text's next words, from where the last utterance ended
(`spoken_prefix`, cheaper than recognising the words); where that finds nothing or the words
do not align, the utterance's words are recognised as without a text, and the place in the
text found again from them (`resume_at`).

Its setup is ``{"text"}`` (null for none); each request an utterance's audio, each answer
``{"phones", "cursor"}`` (times from the utterance's first sample; the place in the text after
it, which the live face's `reading.TextFollower` takes where it has lost its own).
"""

from __future__ import annotations

from difflib import SequenceMatcher

import numpy as np

from visemesh.speech.worker import Worker, serve


class Refiner:
    """Utterances in (`submit`), their phones out (`phones_of`) as they are done."""

    def __init__(self, text: str | None = None) -> None:
        self._worker = Worker("visemesh.speech.refiner", {"text": text})

    def phones_of(self, index: int) -> list[dict] | None:
        """The utterance's phones, or None until the worker has answered."""
        answer = self._worker.results.get(index)
        return None if answer is None else answer["phones"]

    def reading_of(self, index: int) -> tuple[int, bool | None] | None:
        """With a text, the place in it after the utterance (words read before the next) and
        whether the utterance was read from it (None: too few words to tell); None until the
        worker has answered."""
        answer = self._worker.results.get(index)
        return None if answer is None else (answer["cursor"], answer["read"])

    def submit(self, pcm: np.ndarray) -> int:
        return self._worker.submit({}, pcm)

    def wait(self, timeout_s: float) -> None:
        self._worker.wait(timeout_s)

    def close(self) -> None:
        self._worker.close()


# How far the words the language model recognises in an utterance must agree with the
# text's words found in it (difflib's ratio, 2 * matches / both lengths) for it to count as
# read from the text: the search for the text's words finds some in any speech.
WORDS_AGREE = 0.3
VERDICT_WORDS = 3  # the fewest words recognised in an utterance that can tell it was not read


def resume_at(words: list[str], heard: list[str], cursor: int, reach: int = 8) -> int:
    """Where the text goes on after an utterance whose words were recognised as ``heard``:
    just after the last of them that matches, in order, one of the text's next
    ``2 * len(heard) + reach`` words; ``cursor`` where none does."""
    window = words[cursor : cursor + 2 * len(heard) + reach]
    blocks = SequenceMatcher(None, heard, window, autojunk=False).get_matching_blocks()
    matched = [b for b in blocks if b.size]
    return cursor + matched[-1].b + matched[-1].size if matched else cursor


def refine(setup: dict):
    """The worker's side: the function that answers each utterance (`serve`)."""
    from visemesh.speech.alignment import Params, kept_decoder, segment_audio
    from visemesh.speech.lexicon import tokenise
    from visemesh.speech.reading import READ_AHEAD_WORDS, reading_decoder, reading_window
    from visemesh.speech.recogniser import spoken_prefix

    params, decoders = Params(), {}
    words = tokenise(setup["text"]) if setup.get("text") else []
    place = {"cursor": 0}
    if words:
        decoders[False] = reading_decoder(words)  # the alignments' decoder too

    def answer(request: dict, pcm: np.ndarray) -> dict:
        # the words the language model hears, aligned: the utterance's phones unless it is
        # read from the text
        phones, report = segment_audio(pcm, params, decoders=decoders)
        cursor, read = place["cursor"], None
        if not words:
            return _answer(phones, cursor, read)
        heard = report["recognised"].split() if report["recognised"] else []
        base, starts = reading_window(cursor)
        ahead = words[base : base + READ_AHEAD_WORDS]
        found = spoken_prefix(kept_decoder(decoders, with_lm=False), pcm, ahead, starts)
        if found is not None and heard:
            first, count = found
            run = ahead[first : first + count]
            if SequenceMatcher(None, heard, run, autojunk=False).ratio() >= WORDS_AGREE:
                aligned, how = segment_audio(pcm, params, " ".join(run), decoders=decoders)
                # a chunk aligned only at the widest beam (a hoarse voice) still aligned
                if all(c["result"] != "spread evenly" for c in how["chunks"]):
                    phones, read, place["cursor"] = aligned, True, base + first + count
        if not read and heard:
            # not read where it was thought (a word skipped, a sentence added): the place is
            # found again after the last recognised word that the text's next words hold
            place["cursor"] = resume_at(words, heard, cursor)
            # too few words to tell (a cough taken for a word, "yes"): no word on it
            read = False if len(heard) >= VERDICT_WORDS else None
        return _answer(phones, place["cursor"], read)

    return answer


def _answer(phones: list[dict], cursor: int, read: bool | None) -> dict:
    spoken = [
        {"start_s": p["start_s"], "end_s": p["end_s"], "phone": p["phone"]}
        for p in phones
        if p["phone"] != "sil"
    ]
    return {"phones": spoken, "cursor": cursor, "read": read}


if __name__ == "__main__":
    serve(refine)
