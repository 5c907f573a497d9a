"""Live viseme cues: what the face shows now, decided from the phones heard so far.

The offline timeline (`visemesh.speech.timeline`) knows each viseme's next keyframe before it
shows the one before; live, a viseme is known only once the recogniser hears its phone. The
same rules are kept where they can be (docs/method.md, "Live"):

- the phones become visemes through the same inventory table, equal neighbours merged;
- a keyframe sits at each viseme segment's start; the page eases to it from the shape it shows
  over one frame with the session's interpolation (the offline ease spans the interval between
  two keyframes, which live is not known until the second one is heard);
- the flicker rule: the newest segment is shown only once it has lasted ``min_segment_frames``
  frames of the audio heard, unless it holds a closure phone (P, B, M, F, V): those are sent at
  once, and the page holds their full weight for at least a frame;
- a segment the recogniser later revises is sent again: each cue says which audio time it
  starts at, the newest cue wins.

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

    table : phone -> viseme (the session inventory's, `inventory_of`).
    fps   : the session's frame rate; min_segment_frames : the timeline's flicker rule.
    """

    def __init__(self, table: dict[str, str], fps: float, min_segment_frames: int) -> None:
        self._table = table
        self.settle_s = min_segment_frames / fps
        self._last: tuple[float, str] | None = None  # (time_s, viseme) of the newest cue sent
        self.sent: list[dict] = []

    def update(self, phones: list[dict], heard_s: float, speaking: bool) -> list[dict]:
        """New cues for the phones heard up to ``heard_s``.

        phones   : the stream's phones (no silences), times from its first sample.
        speaking : an utterance is open, so the time after its last phone is not yet decided
                   (otherwise it is silence, and the face goes to rest).
        """
        end = phones[-1]["end_s"] if phones else 0.0
        filled = contiguous(phones, end) if phones else []
        if not speaking and heard_s > end:
            filled.append({"start_s": end, "end_s": heard_s, "phone": SILENCE, "word": None})
        segments = viseme_segments(filled, self._table)
        shown = [
            s
            for k, s in enumerate(segments)
            if k < len(segments) - 1
            or s["closures"]
            or (not speaking and s["phones"] == [SILENCE])
            or heard_s - s["start_s"] >= self.settle_s - 1e-9
        ]
        last_start = self._last[0] if self._last else float("-inf")
        # every segment newer than the last cue, in order (a closure among them is not
        # skipped), and the newest one again if a revision changed it
        fresh = [s for s in shown if round(s["start_s"], 6) > last_start + 1e-9]
        if not fresh and shown and self._key(shown[-1]) != self._last:
            fresh = [shown[-1]]
        new = []
        for seg in fresh:
            new.append(
                {
                    "time_s": round(seg["start_s"], 6),
                    "viseme": seg["viseme"],
                    "phone": seg["phones"][0],
                    "closure": bool(seg["closures"]),
                    "heard_s": round(heard_s, 6),
                }
            )
            self._last = self._key(seg)
        self.sent += new
        return new

    @staticmethod
    def _key(segment: dict) -> tuple[float, str]:
        return (round(segment["start_s"], 6), segment["viseme"])


def final_phones(phones: list[dict], duration_s: float) -> list[dict]:
    """The take's phones as the segment stage writes them: contiguous over [0, duration_s]."""
    return contiguous([dict(p, word=None) for p in phones], duration_s)
