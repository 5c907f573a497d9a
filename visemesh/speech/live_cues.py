"""Live viseme cues: what the face shows now, decided from the phones heard so far.

The offline timeline (`visemesh.speech.timeline`) knows each viseme's next keyframe before it
shows the one before; live, a viseme is known only once the recogniser hears its phone. The
same rules are kept where they can be (docs/method.md, "Live"):

- the phones become visemes through the same inventory table, equal neighbours merged;
- the newest segment (the phone being spoken now, `PhoneStream.tail`, after what the
  utterance's hypothesis holds) is what the face shows: a cue goes out each time its viseme
  changes, with the segment's start in the audio;
- the page eases to each cue from the shape it shows over one frame with the session's
  interpolation (the offline ease spans the interval between two keyframes, which live is not
  known until the second one is heard), and holds a closure's (P, B, M, F, V) full weight a
  frame before the next ease;
- the flicker rule: a new viseme may be asked to stay the newest for ``settle_s`` of the
  audio before it is sent (0 by default: each 10 ms it adds delays every cue), closures and
  the rest after an utterance excepted.

`LiveCues.update` turns `visemesh.speech.streaming.PhoneStream`'s phones into new cues;
`final_phones` makes the take's last phones contiguous phones for the offline stages (the
recording, `--record`).
"""

from __future__ import annotations

from visemesh.speech.alignment import contiguous
from visemesh.speech.phonemes import SILENCE
from visemesh.speech.timeline import viseme_segments


class LiveCues:
    """Cues ``{time_s, viseme, phone, closure, heard_s}`` from successive phone hypotheses.

    table    : phone -> viseme (the session inventory's, `inventory_of`).
    settle_s : the live flicker rule (see the module's docstring).
    """

    def __init__(self, table: dict[str, str], settle_s: float = 0.0) -> None:
        self._table = table
        self.settle_s = settle_s
        self._shown: str | None = None  # the viseme of the newest cue sent
        self._candidate: tuple[str, float] | None = None  # the newest viseme, and since when
        self.sent: list[dict] = []

    def update(
        self, phones: list[dict], heard_s: float, speaking: bool, tail: dict | None = None
    ) -> list[dict]:
        """New cues for the phones heard up to ``heard_s``.

        phones   : the stream's phones (no silences), times from its first sample.
        speaking : an utterance is open, so the time after its last phone is not yet decided
                   (otherwise it is silence, and the face goes to rest).
        tail     : the phone being spoken now (`PhoneStream.tail`): the newest segment.
        """
        if speaking and tail is not None:
            # the phone being spoken now is the newest segment; the utterance's hypothesis,
            # a phone behind, gives what came before it
            before = [
                dict(p, end_s=min(p["end_s"], tail["start_s"]))
                for p in phones
                if p["start_s"] < tail["start_s"] - 1e-6
            ]
            phones = before + [tail]
        end = phones[-1]["end_s"] if phones else 0.0
        filled = contiguous(phones, end) if phones else []
        if not speaking and heard_s > end:
            filled.append({"start_s": end, "end_s": heard_s, "phone": SILENCE, "word": None})
        segments = viseme_segments(filled, self._table)
        if not segments:
            return []
        newest = segments[-1]
        viseme = newest["viseme"]
        if self._candidate is None or self._candidate[0] != viseme:
            self._candidate = (viseme, heard_s)
        steady = heard_s - self._candidate[1] >= self.settle_s - 1e-9
        at_rest = not speaking and newest["phones"] == [SILENCE]
        if viseme == self._shown:
            return []
        if not (steady or newest["closures"] or at_rest):
            return []
        new = [
            {
                "time_s": round(newest["start_s"], 6),
                "viseme": viseme,
                "phone": newest["phones"][0],
                "closure": bool(newest["closures"]),
                "heard_s": round(heard_s, 6),
            }
        ]
        self._shown = viseme
        self.sent += new
        return new


def final_phones(phones: list[dict], duration_s: float) -> list[dict]:
    """The take's phones as the segment stage writes them: contiguous over [0, duration_s]."""
    return contiguous([dict(p, word=None) for p in phones], duration_s)
