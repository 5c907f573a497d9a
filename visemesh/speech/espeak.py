"""eSpeak NG through ctypes: grapheme-to-phoneme and speech synthesis, offline.

The library and its data ship in the ``espeakng-loader`` wheel (eSpeak NG, GPL-3.0-or-later,
which visemesh's licence allows). eSpeak NG keeps one global engine per process, so every call
here holds one lock; the engine is initialised once, lazily, in synchronous mode (the synthesis
callback runs inside ``espeak_Synth``, so no audio device and no thread of its own).

- `text_to_phonemes(word)` : eSpeak's IPA for a word, mapped to internal ARPAbet phones; the
  forced aligner's fallback for words its dictionary lacks.
- `synthesize(text)`       : speech as int16 samples and the sample rate (22050 Hz for the
  default voices).
- `speak(text)`            : the same speech with its phones: eSpeak's own phoneme events
  (``espeakEVENT_PHONEME``, enabled by ``espeakINITIALIZE_PHONEME_EVENTS`` with IPA names),
  timed to the sample by each event's ``sample`` field, mapped to ARPAbet and given the word
  of the ``espeakEVENT_WORD`` they follow: exact labels for the virtual studio's demo speech.

eSpeak names some phonemes that are two ARPAbet phones (``ɛɹ`` in "there", ``aɪə`` in "fire");
`speak` splits such a phoneme's interval evenly between them. A phoneme event with an empty
name is a pause. Within one process the engine keeps state between utterances (its output for
the same text may differ after other text), so a caller that needs the same bytes every time
synthesises in a fresh process.
"""

from __future__ import annotations

import ctypes
import threading
from dataclasses import dataclass

import numpy as np

from pipeline import InputError
from visemesh.speech.phonemes import SILENCE, ipa_to_arpabet

_AUDIO_OUTPUT_SYNCHRONOUS = 2
_INITIALIZE_DONT_EXIT = 0x8000
_INITIALIZE_PHONEME_EVENTS = 0x0001
_INITIALIZE_PHONEME_IPA = 0x0002
_EVENT_LIST_TERMINATED, _EVENT_WORD, _EVENT_END, _EVENT_PHONEME = 0, 1, 5, 7
_CHARS_UTF8 = 1
_POS_CHARACTER = 1
_PARAM_RATE = 1
_PHONEMES_IPA = 0x02

_LOCK = threading.Lock()
_STATE: dict = {}


class _Event(ctypes.Structure):
    """speak_lib.h's espeak_EVENT; ``id`` is the union (number, name pointer, char[8])."""

    _fields_ = [
        ("type", ctypes.c_int),
        ("unique_identifier", ctypes.c_uint),
        ("text_position", ctypes.c_int),
        ("length", ctypes.c_int),
        ("audio_position", ctypes.c_int),
        ("sample", ctypes.c_int),
        ("user_data", ctypes.c_void_p),
        ("id", ctypes.c_char * 8),
    ]


_CALLBACK = ctypes.CFUNCTYPE(
    ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int, ctypes.POINTER(_Event)
)


@dataclass(frozen=True)
class Speech:
    """Synthesised speech and its phones.

    samples : (n,) int16 mono.   rate : samples per second.
    phones  : contiguous ``{"start_s", "end_s", "phone", "word", "espeak"}`` covering
              0..n/rate: ARPAbet without stress or "sil", the word spoken (None in pauses)
              and eSpeak's IPA name of the phoneme it came from ("" for pauses).
    words   : ``{"start_s", "end_s", "word"}`` in order: each word from its first phone's
              start to its last phone's end (pauses fall between words).
    """

    samples: np.ndarray
    rate: int
    phones: list
    words: list

    @property
    def duration_s(self) -> float:
        return len(self.samples) / self.rate


def _engine() -> tuple[ctypes.CDLL, int]:
    """The loaded library and its output sample rate; the caller holds `_LOCK`."""
    if "lib" not in _STATE:
        import espeakng_loader

        lib = ctypes.CDLL(espeakng_loader.get_library_path())
        lib.espeak_Initialize.restype = ctypes.c_int
        lib.espeak_Initialize.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_char_p, ctypes.c_int]
        lib.espeak_SetSynthCallback.argtypes = [_CALLBACK]
        lib.espeak_SetVoiceByName.argtypes = [ctypes.c_char_p]
        lib.espeak_SetParameter.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int]
        lib.espeak_Synth.argtypes = [
            ctypes.c_void_p,
            ctypes.c_size_t,
            ctypes.c_uint,
            ctypes.c_int,
            ctypes.c_uint,
            ctypes.c_uint,
            ctypes.c_void_p,
            ctypes.c_void_p,
        ]
        lib.espeak_TextToPhonemes.restype = ctypes.c_char_p
        lib.espeak_TextToPhonemes.argtypes = [
            ctypes.POINTER(ctypes.c_char_p),
            ctypes.c_int,
            ctypes.c_int,
        ]
        path = espeakng_loader.get_data_path().encode()
        # Phoneme events only add events to the callback; the audio is the same without them.
        options = _INITIALIZE_DONT_EXIT | _INITIALIZE_PHONEME_EVENTS | _INITIALIZE_PHONEME_IPA
        rate = lib.espeak_Initialize(_AUDIO_OUTPUT_SYNCHRONOUS, 0, path, options)
        if rate <= 0:
            raise RuntimeError(f"eSpeak NG failed to initialise with data at {path.decode()}")
        _STATE.update(lib=lib, rate=rate, voice=None)
    return _STATE["lib"], _STATE["rate"]


def _set_voice(lib: ctypes.CDLL, voice: str) -> None:
    if _STATE.get("voice") != voice:
        if lib.espeak_SetVoiceByName(voice.encode()) != 0:
            raise InputError(f"eSpeak NG has no voice {voice!r}; use e.g. 'en-us' or 'en'")
        _STATE["voice"] = voice


def text_to_phonemes(word: str, voice: str = "en-us") -> list[str]:
    """A word's pronunciation as internal ARPAbet phones (no stress), from eSpeak NG's rules.

    word : one word or a short phrase (e.g. ``"yknow"``). Returns [] for text with no sounds.
    """
    with _LOCK:
        lib, _ = _engine()
        _set_voice(lib, voice)
        buffer = ctypes.create_string_buffer(word.encode("utf-8"))
        pointer = ctypes.c_char_p(ctypes.addressof(buffer))
        parts = []
        # eSpeak returns one clause per call and advances the pointer; NULL at the end.
        while pointer.value:
            out = lib.espeak_TextToPhonemes(ctypes.byref(pointer), _CHARS_UTF8, _PHONEMES_IPA)
            if out:
                parts.append(out.decode("utf-8", "replace"))
    return ipa_to_arpabet(" ".join(parts))


def synthesize(
    text: str, words_per_minute: int = 150, voice: str = "en-us"
) -> tuple[np.ndarray, int]:
    """Speak ``text``: (samples (n,) int16 mono, sample rate in Hz).

    words_per_minute : eSpeak's rate, 80-450.
    """
    samples, rate, _ = _synthesize(text, words_per_minute, voice)
    return samples, rate


def speak(text: str, words_per_minute: int = 150, voice: str = "en-us") -> Speech:
    """Speak ``text`` and label it with eSpeak's own phonemes, timed to the sample.

    words_per_minute : eSpeak's rate, 80-450.
    Returns a `Speech`; its phones end where the audio ends.
    """
    samples, rate, events = _synthesize(text, words_per_minute, voice)
    phones, words = phones_from_events(events, text, len(samples), rate)
    return Speech(samples, rate, phones, words)


def phones_from_events(
    events: list[tuple[int, int, int, int, str]], text: str, n_samples: int, rate: int
) -> tuple[list[dict], list[dict]]:
    """eSpeak events ``(type, text_position, length, sample, name)`` as (phones, words), laid
    out as in `Speech`.

    text_position is 1-based in characters of ``text``; a phoneme event carries the position
    of its word. Each phoneme lasts from its event's sample to the next phoneme's (the last one
    to ``n_samples``). Names that map to several ARPAbet phones share the interval evenly.
    """
    words = {
        pos: text[pos - 1 : pos - 1 + length]
        for kind, pos, length, _, _ in events
        if kind == _EVENT_WORD
    }
    starts = [
        (sample, name, pos) for kind, pos, _, sample, name in events if kind == _EVENT_PHONEME
    ]
    phones: list[dict] = []
    spans: dict[int, list[float]] = {}  # word position -> [start_s, end_s]

    def add(start, end, phone, pos, name):
        if end <= start:
            return
        if phone == SILENCE and phones and phones[-1]["phone"] == SILENCE:
            phones[-1]["end_s"] = end / rate  # a pause after a pause: one silence
            return
        word = words.get(pos) if phone != SILENCE else None
        phones.append(
            {
                "start_s": start / rate,
                "end_s": end / rate,
                "phone": phone,
                "word": word,
                "espeak": name,
            }
        )
        if word is not None:
            spans.setdefault(pos, [start / rate, end / rate])[1] = end / rate

    cursor = 0
    for i, (sample, name, pos) in enumerate(starts):
        start = max(cursor, min(sample, n_samples))
        end = min(starts[i + 1][0], n_samples) if i + 1 < len(starts) else n_samples
        add(cursor, start, SILENCE, None, "")  # leading silence before the first event
        arpabet = ipa_to_arpabet(name) if name else []
        if not arpabet:
            add(start, end, SILENCE, None, name)
        else:
            edges = np.linspace(start, end, len(arpabet) + 1).round().astype(int)
            for phone, a, b in zip(arpabet, edges[:-1], edges[1:]):
                add(int(a), int(b), phone, pos, name)
        cursor = max(cursor, end)
    add(cursor, n_samples, SILENCE, None, "")
    spoken = [
        {"start_s": a, "end_s": b, "word": words[pos]}
        for pos, (a, b) in sorted(spans.items(), key=lambda kv: kv[1][0])
    ]
    return phones, spoken


def _synthesize(
    text: str, words_per_minute: int, voice: str
) -> tuple[np.ndarray, int, list[tuple[int, int, int, int, str]]]:
    """Samples, rate and the events (type, text_position, length, sample, phoneme name)."""
    if not 80 <= int(words_per_minute) <= 450:
        raise InputError(f"words_per_minute must be within 80-450, got {words_per_minute}")
    chunks: list[np.ndarray] = []
    events: list[tuple[int, int, int, int, str]] = []

    def collect(wav, count, event):
        if count > 0:
            chunks.append(np.ctypeslib.as_array(wav, shape=(count,)).copy())
        i = 0
        while event and event[i].type != _EVENT_LIST_TERMINATED:
            e = event[i]
            # A phoneme event's id is its name: up to 8 UTF-8 bytes, zero-terminated if shorter.
            name = (
                bytes(e.id).split(b"\0")[0].decode("utf-8", "replace")
                if e.type == _EVENT_PHONEME
                else ""
            )
            events.append((int(e.type), int(e.text_position), int(e.length), int(e.sample), name))
            i += 1
        return 0

    callback = _CALLBACK(collect)
    with _LOCK:
        lib, rate = _engine()
        _set_voice(lib, voice)
        lib.espeak_SetSynthCallback(callback)
        lib.espeak_SetParameter(_PARAM_RATE, int(words_per_minute), 0)
        data = text.encode("utf-8") + b"\0"
        lib.espeak_Synth(data, len(data), 0, _POS_CHARACTER, 0, _CHARS_UTF8, None, None)
        lib.espeak_Synchronize()
    samples = np.concatenate(chunks) if chunks else np.zeros(0, np.int16)
    return samples.astype(np.int16), rate, events
