"""Following a text the speaker reads, live: where in it the speaker is, and the phone now.

With a text (``visemesh live --text``), the phone being spoken now need not be guessed from
the audio alone among all 39 phones: it is one of the few the text says come next.
`TextFollower` decodes each utterance as it arrives under a grammar of a first part of the
text's next words (`recogniser.prefix_grammar`, the refiner's search), beginning at about the
place where the last utterance ended (`reading_window`: words skipped, or noise taken for a
word, move the place a little); its partial hypothesis tells how many of them have been read.
The phone being spoken now (`TextFollower.tail`) is decoded from the last moments of the audio
under a grammar of the phones of the last word read and the next ``FOLLOW_WORDS``: any run of
them, in order (`recogniser.phone_run_grammar`).

The search finds the text's words in any speech, read or not. Whether the speaker reads the
text is the refiner's word (`refiner.refine`: the words the language model hears in each
finished utterance against the text's words found in it): while it says not, the phone now is
left to the phone decoder (`tail` is None) and the place to the refiner, which finds it again
from the words recognised (`refiner.resume_at`; `move_to`).
"""

from __future__ import annotations

import numpy as np

from visemesh.speech.phonemes import to_arpabet
from visemesh.speech.recogniser import (
    FRAME_S,
    PHONE_WORD_PREFIX,
    add_phone_words,
    make_decoder,
    phone_run_grammar,
    prefix_grammar,
    run_start,
    segments,
)

READ_AHEAD_WORDS = 60  # the most words of the text one utterance is looked for in
# An utterance's reading may begin up to BACK_WORDS before the place (noise before it was
# taken for the text's next words) or SKIP_WORDS after it (words skipped, or missed).
BACK_WORDS = 2
SKIP_WORDS = 3
# Words after the last one read whose phones the phone now may be: the partial hypothesis
# holds a word only once it has ended, so the word being spoken is the next, or the one
# after where the hypothesis lags.
FOLLOW_WORDS = 2


def reading_window(cursor: int) -> tuple[int, int]:
    """(base, starts): an utterance read from about ``cursor`` is looked for in the text's
    words from ``base`` on, its reading beginning at one of the first ``starts`` of them."""
    base = max(0, cursor - BACK_WORDS)
    return base, cursor - base + SKIP_WORDS + 1


def reading_decoder(words: list[str]):
    """A grammar decoder (no language model) whose dictionary holds ``words``: those it lacks
    added with `lexicon.pronounce`'s pronunciations."""
    from visemesh.speech.lexicon import pronounce

    decoder = make_decoder(with_lm=False)
    for word, phones in sorted(pronounce(words, decoder.lookup_word, {})[0].items()):
        decoder.add_word(word, phones, True)
    return decoder


class TextFollower:
    """The place in ``text`` (`cursor`, words read before the current utterance) and the phone
    being spoken now, from the audio of each utterance (`begin`, `feed`, `end`)."""

    def __init__(self, text: str) -> None:
        from visemesh.speech.lexicon import tokenise

        self.words = tokenise(text)
        self._decoder = reading_decoder(self.words)
        self._phones = {w: self._decoder.lookup_word(w).split() for w in set(self.words)}
        self._tail_decoder = make_decoder(with_lm=False)
        add_phone_words(self._tail_decoder)
        self._tail_grammar: tuple[str, ...] | None = None  # the phones the tail search holds
        self.cursor = 0
        self._reading = False  # the current utterance is being decoded in the text
        self._base, self._starts = 0, 1  # its grammar's words and first places (`reading_window`)
        self._place: int | None = None  # the place after the words read so far in it
        # the speaker reads the text (the refiner's word): where not, the phone now is left to
        # the phone decoder and the place to the refiner, which finds it again from the words
        self.following = True

    def move_to(self, cursor: int) -> None:
        """Take the place in the text from elsewhere (the refiner's, found from the words
        recognised)."""
        self.cursor = cursor

    def begin(self, pcm: np.ndarray) -> None:
        """An utterance begins with ``pcm`` ((n,) int16 at 16 kHz). It is decoded in the text
        only while `following` (otherwise the place is the refiner's to find)."""
        self._base, self._starts = reading_window(self.cursor)
        ahead = self.words[self._base : self._base + READ_AHEAD_WORDS]
        self._reading, self._place = False, None
        if not ahead or not self.following:
            return
        try:
            self._decoder.add_jsgf_string("reading", prefix_grammar(ahead, self._starts))
            self._decoder.activate_search("reading")
            self._decoder.start_utt()
        except (RuntimeError, ValueError):
            return
        self._reading = True
        self.feed(pcm)

    def feed(self, pcm: np.ndarray) -> None:
        """The utterance goes on with ``pcm``."""
        if not self._reading:
            return
        self._decoder.process_raw(np.asarray(pcm, "<i2").tobytes(), False, False)
        if self._decoder.hyp() is not None:
            self._place = self._read_to()

    def end(self) -> None:
        """The utterance has ended: the place moves past the words it read."""
        if not self._reading:
            return
        self._decoder.end_utt()
        self._reading = False
        place = self._read_to() if self._decoder.hyp() is not None else None
        if place is not None:
            self.cursor = place

    def _read_to(self) -> int | None:
        # the place after the words of the hypothesis, which begin at one of the starts
        ahead = self.words[self._base : self._base + READ_AHEAD_WORDS]
        run = [word for word, _, _ in segments(self._decoder)]
        first = run_start(ahead, run, self._starts)
        return None if first is None else self._base + first + len(run)

    def tail(self, window: np.ndarray, start_s: float) -> dict | None:
        """The phone being spoken at the end of ``window`` (the last moments of the audio,
        beginning at ``start_s`` in the stream), as `PhoneStream.tail`; None where the
        utterance is not being read in the text or no run of its next phones fits."""
        if not (self._reading and self.following):
            return None
        place = self.cursor if self._place is None else self._place
        words = self.words[max(0, place - 1) : place + FOLLOW_WORDS]
        phones = tuple(p for w in words for p in self._phones[w])
        if not phones:
            return None
        decoder = self._tail_decoder
        try:
            if phones != self._tail_grammar:
                decoder.add_jsgf_string("next", phone_run_grammar(list(phones)))
                decoder.activate_search("next")
                self._tail_grammar = phones
            decoder.start_utt()
            decoder.process_raw(np.asarray(window, "<i2").tobytes(), False, True)
            decoder.end_utt()
        except (RuntimeError, ValueError):
            self._tail_grammar = None
            return None
        said = [s for s in decoder.seg() or [] if s.word.startswith(PHONE_WORD_PREFIX)]
        if not said:
            return None
        last = said[-1]
        return {
            "start_s": round(start_s + last.start_frame * FRAME_S, 6),
            "end_s": round(start_s + (last.end_frame + 1) * FRAME_S, 6),
            "phone": to_arpabet(last.word[len(PHONE_WORD_PREFIX) :].upper()),
        }
