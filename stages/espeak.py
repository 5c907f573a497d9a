"""eSpeak NG through ctypes: grapheme-to-phoneme and speech synthesis, offline.

The library and its data ship in the ``espeakng-loader`` wheel (eSpeak NG, GPL-3.0-or-later,
which visemesh's licence allows). eSpeak NG keeps one global engine per process, so every call
here holds one lock; the engine is initialised once, lazily, in synchronous mode (the synthesis
callback runs inside ``espeak_Synth``, so no audio device and no thread of its own).

- `text_to_phonemes(word)` : eSpeak's IPA for a word, mapped to internal ARPAbet phones; the
  forced aligner's fallback for words its dictionary lacks.
- `synthesize(text)`       : speech as int16 samples and the sample rate (22050 Hz for the
  default voices), for the virtual studio's demo speech.
"""
from __future__ import annotations

import ctypes
import threading

import numpy as np

from pipeline import InputError

from .phonemes import ipa_to_arpabet

_AUDIO_OUTPUT_SYNCHRONOUS = 2
_INITIALIZE_DONT_EXIT = 0x8000
_CHARS_UTF8 = 1
_POS_CHARACTER = 1
_PARAM_RATE = 1
_PHONEMES_IPA = 0x02

_LOCK = threading.Lock()
_STATE: dict = {}
_CALLBACK = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int,
                             ctypes.c_void_p)


def _engine() -> tuple[ctypes.CDLL, int]:
    """The loaded library and its output sample rate; the caller holds `_LOCK`."""
    if "lib" not in _STATE:
        import espeakng_loader
        lib = ctypes.CDLL(espeakng_loader.get_library_path())
        lib.espeak_Initialize.restype = ctypes.c_int
        lib.espeak_Initialize.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_char_p,
                                          ctypes.c_int]
        lib.espeak_SetSynthCallback.argtypes = [_CALLBACK]
        lib.espeak_SetVoiceByName.argtypes = [ctypes.c_char_p]
        lib.espeak_SetParameter.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int]
        lib.espeak_Synth.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_uint,
                                     ctypes.c_int, ctypes.c_uint, ctypes.c_uint,
                                     ctypes.c_void_p, ctypes.c_void_p]
        lib.espeak_TextToPhonemes.restype = ctypes.c_char_p
        lib.espeak_TextToPhonemes.argtypes = [ctypes.POINTER(ctypes.c_char_p), ctypes.c_int,
                                              ctypes.c_int]
        path = espeakng_loader.get_data_path().encode()
        rate = lib.espeak_Initialize(_AUDIO_OUTPUT_SYNCHRONOUS, 0, path, _INITIALIZE_DONT_EXIT)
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


def synthesize(text: str, words_per_minute: int = 150,
               voice: str = "en-us") -> tuple[np.ndarray, int]:
    """Speak ``text``: (samples (n,) int16 mono, sample rate in Hz).

    words_per_minute : eSpeak's rate, 80-450.
    """
    if not 80 <= int(words_per_minute) <= 450:
        raise InputError(f"words_per_minute must be within 80-450, got {words_per_minute}")
    chunks: list[np.ndarray] = []

    def collect(wav, count, _events):
        if count > 0:
            chunks.append(np.ctypeslib.as_array(wav, shape=(count,)).copy())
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
    return samples.astype(np.int16), rate
