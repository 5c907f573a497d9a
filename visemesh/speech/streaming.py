"""Live phone recognition: pocketsphinx's phone decoder fed audio as it arrives.

`PhoneStream.feed` takes blocks of 16 kHz int16 samples (any length) and returns the phones heard
so far: those of finished utterances, which no longer change, and the current utterance's best
hypothesis, whose last phones may still change as more audio comes. Utterances are the WebRTC
voice activity detector's speech: one starts at the first speech frame (with the audio just
before it, so a soft onset is not cut) and ends after ``min_pause_s`` of non-speech, so silence
and hum are never decoded and give no phones, and each decode stays short (the decoder's
partial hypothesis is a backtrace over the whole utterance, redone at every block).

That hypothesis holds a phone only once the decoder's best path has left it, a whole phone
late. `tail` is the phone being spoken now: after each block the last ``TAIL_S`` of the audio
is decoded on its own, as a whole utterance, by a second decoder; ending that utterance makes
its last phone part of the result, about 30 ms after it began. It is a guess from little
context, which the utterance's hypothesis corrects when it catches up.

With ``text`` (what the speaker reads), the phone being spoken now is found among the phones
the text says come next (`visemesh.speech.reading.TextFollower`, which follows the place in
the text), the phone decoder's guess kept for where the utterance is not found in the text.

With ``refine``, each finished utterance is also segmented as the offline stage does (words
from the language model, their phones aligned: `visemesh.speech.refiner`, in a worker process),
and its phones replace the phone decoder's once they come back (aligned with the words of
``text`` it holds, where the speaker reads one): the take's phones are then as
good as an offline run on each utterance, while the face was driven by the fast guesses.

Phones are ``{"start_s", "end_s", "phone"}`` dicts in ARPAbet, times from the stream's first
sample, on the decoder's 10 ms frames; silence and the model's noise phones are left out (the
gaps between phones are silence, `visemesh.speech.alignment.contiguous` fills them).
"""

from __future__ import annotations

import os

import numpy as np

from visemesh.speech.phonemes import to_arpabet
from visemesh.speech.recogniser import FRAME_S
from visemesh.speech.voice import RATE, VAD_FRAME_S

PRE_ROLL_S = 0.15  # audio before the detector's first speech frame fed to the utterance
TAIL_S = 0.15  # the audio decoded anew after each block for the phone being spoken now
# The phone trigram's weight for that window (pocketsphinx's default is 6.5): over 0.15 s the
# trigram's context is mostly cut off, and weighed less it lets the right viseme reach the
# page sooner and more often (bench/live.py's latency and share of phones shown).
TAIL_LANGUAGE_WEIGHT = 1.0
VAD_SAMPLES = int(RATE * VAD_FRAME_S)


def phone_decoder(language_weight: float | None = None):
    """pocketsphinx's en-us model searching phones under its phone trigram model (no words),
    weighed by ``language_weight`` against the acoustics (None: pocketsphinx's default)."""
    from pocketsphinx import Decoder, get_model_path

    model = os.path.join(get_model_path(), "en-us", "en-us-phone.lm.bin")
    extra = {} if language_weight is None else {"lw": language_weight}
    return Decoder(loglevel="FATAL", allphone=model, lm=None, bestpath=False, **extra)


class PhoneStream:
    """Phones from audio fed block by block (see the module's docstring).

    vad_aggressiveness : WebRTC VAD mode 0 (lenient) - 3 (strict), as the segment stage's.
    min_pause_s        : non-speech this long ends an utterance.
    """

    def __init__(
        self,
        vad_aggressiveness: int = 2,
        min_pause_s: float = 0.3,
        refine: bool = False,
        text: str | None = None,
    ) -> None:
        import webrtcvad

        from visemesh.speech.reading import TextFollower
        from visemesh.speech.refiner import Refiner

        self._refiner = Refiner(text) if refine else None
        self._follower = TextFollower(text) if text else None
        self._utterances: list[tuple[float, list[dict], int | None]] = []  # (start_s, phones, id)
        self._audio: list[np.ndarray] = []  # the current utterance's samples

        self._vad = webrtcvad.Vad(vad_aggressiveness)
        self._decoder = phone_decoder()
        self._tail_decoder = phone_decoder(TAIL_LANGUAGE_WEIGHT)
        self._window = np.zeros(0, dtype=np.int16)  # the last TAIL_S of the audio
        self._pause_frames = max(1, int(round(min_pause_s / VAD_FRAME_S)))
        self._pending = np.zeros(0, dtype=np.int16)  # samples not yet in a VAD frame
        self._recent: list[np.ndarray] = []  # the last frames, for the pre-roll
        self._samples = 0  # samples taken into VAD frames so far
        self._utterance_start: int | None = None  # sample where the current utterance began
        self._quiet = 0  # non-speech frames since the last speech frame
        self.current: list[dict] = []  # the current utterance's hypothesis
        self.tail: dict | None = None  # the phone being spoken now, a guess

    @property
    def heard_s(self) -> float:
        """Seconds of audio taken in (the end of the last whole VAD frame)."""
        return self._samples / RATE

    @property
    def speaking(self) -> bool:
        """An utterance is open: the time after its last phone is not decided yet."""
        return self._utterance_start is not None

    @property
    def final(self) -> list[dict]:
        """The phones of the finished utterances (refined where the refiner has answered)."""
        return [p for k in range(len(self._utterances)) for p in self._utterance_phones(k)]

    def recent(self, count: int = 8) -> list[dict]:
        """The last ``count`` phones heard, or more (what the live cues need: `phones` grows
        with the take, and is read only at its end)."""
        out = list(self.current)
        k = len(self._utterances)
        while len(out) < count and k > 0:
            k -= 1
            out = self._utterance_phones(k) + out
        return out[-count:] if len(out) > count else out

    def _utterance_phones(self, k: int) -> list[dict]:
        start_s, phones, index = self._utterances[k]
        refined = self._refiner.phones_of(index) if index is not None else None
        if refined is None:
            return phones
        return [
            dict(p, start_s=round(start_s + p["start_s"], 6), end_s=round(start_s + p["end_s"], 6))
            for p in refined
        ]

    @property
    def phones(self) -> list[dict]:
        return self.final + self.current

    def feed(self, block: np.ndarray) -> None:
        """Take ``block`` ((n,) int16 at 16 kHz)."""
        block = np.asarray(block, dtype=np.int16).ravel()
        keep = int(TAIL_S * RATE)
        self._window = np.concatenate([self._window, block])[-keep:]
        pcm = np.concatenate([self._pending, block])
        whole = len(pcm) // VAD_SAMPLES * VAD_SAMPLES
        self._pending = pcm[whole:]
        changed = False
        for start in range(0, whole, VAD_SAMPLES):
            changed |= self._frame(pcm[start : start + VAD_SAMPLES])
        if changed and self.speaking:
            self.current = self._hypothesis()
        self.tail = self._tail() if self.speaking else None

    def stop(self) -> list[dict]:
        """The audio has ended: the current utterance is decoded to its end; return `phones`."""
        if self.speaking:
            self._end_utterance()
        return self.phones

    def finish(self, wait_s: float = 60.0) -> list[dict]:
        """`stop`, and give the refiner up to ``wait_s`` for the utterances it has not answered
        (then it is closed); return `phones`."""
        self.stop()
        if self._refiner is not None:
            self._refiner.wait(wait_s)
            self._refiner.close()
        return self.phones

    def _frame(self, frame: np.ndarray) -> bool:
        raw = frame.astype("<i2").tobytes()
        speech = self._vad.is_speech(raw, RATE)
        self._recent = (self._recent + [frame])[-int(np.ceil(PRE_ROLL_S / VAD_FRAME_S)) - 1 :]
        self._samples += len(frame)
        if self._utterance_start is None:
            if not speech:
                return False
            pre_roll = np.concatenate(self._recent)
            self._audio = [pre_roll]
            self._utterance_start = self._samples - len(pre_roll)
            self._decoder.start_utt()
            self._decoder.process_raw(pre_roll.astype("<i2").tobytes(), False, False)
            if self._follower is not None:
                self._follow_refiner()
                self._follower.begin(pre_roll)
            self._quiet = 0
            return True
        self._decoder.process_raw(raw, False, False)
        if self._follower is not None:
            self._follower.feed(frame)
        self._audio.append(frame)
        self._quiet = 0 if speech else self._quiet + 1
        if self._quiet >= self._pause_frames:
            self._end_utterance()
        return True

    def _follow_refiner(self) -> None:
        # the refiner's word on the last utterance: the place in the text after it (found
        # again from the recognised words where the follower lost it); and on the newest one
        # it could tell, whether the speaker reads the text
        if self._refiner is None or not self._utterances:
            return
        reading = self._refiner.reading_of(self._utterances[-1][2])
        if reading is not None:
            self._follower.move_to(reading[0])
        for _, _, index in reversed(self._utterances):
            reading = self._refiner.reading_of(index)
            if reading is not None and reading[1] is not None:
                self._follower.following = reading[1]
                return

    def _end_utterance(self) -> None:
        self._decoder.end_utt()
        if self._follower is not None:
            self._follower.end()
        index = None
        if self._refiner is not None:
            index = self._refiner.submit(np.concatenate(self._audio))
        self._utterances.append((self._utterance_start / RATE, self._hypothesis(), index))
        self._audio = []
        self.current = []
        self.tail = None
        self._utterance_start = None

    def _tail(self) -> dict | None:
        end = (self._samples + len(self._pending)) / RATE
        start_s = end - len(self._window) / RATE
        if self._follower is None:
            return self._guess(start_s)
        # until the utterance's hypothesis holds a phone, the phone decoder tells whether
        # speech has begun: the text's phones are not forced onto the breath before it
        guess = None if self.current else self._guess(start_s)
        if self.current or guess is not None:
            phone = self._follower.tail(self._window, start_s)
            if phone is not None:
                return phone
        return self._guess(start_s) if self.current else guess

    def _guess(self, start_s: float) -> dict | None:
        # the phone decoder's phone now, from the window alone
        decoder = self._tail_decoder
        decoder.start_utt()
        decoder.process_raw(self._window.astype("<i2").tobytes(), False, True)
        decoder.end_utt()
        phones = self._phones(decoder, start_s)
        return phones[-1] if phones else None

    def _hypothesis(self) -> list[dict]:
        return self._phones(self._decoder, self._utterance_start / RATE)

    @staticmethod
    def _phones(decoder, offset: float) -> list[dict]:
        phones = []
        for seg in decoder.seg() or []:
            phone = to_arpabet(seg.word) if seg.word.isalpha() else None
            if phone is None or seg.word == "SIL":
                continue
            phones.append(
                {
                    "start_s": round(offset + seg.start_frame * FRAME_S, 6),
                    "end_s": round(offset + (seg.end_frame + 1) * FRAME_S, 6),
                    "phone": phone,
                }
            )
        return phones
