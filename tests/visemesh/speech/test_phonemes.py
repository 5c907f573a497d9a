"""phonemes: phone sets and IPA/X-SAMPA mapping to ARPAbet."""

from __future__ import annotations

import pytest

from pipeline import InputError
from visemesh.speech.phonemes import detect_phone_set, ipa_to_arpabet, to_arpabet


def test_to_arpabet_reference_cases():
    assert to_arpabet("AH0") == "AH"
    assert to_arpabet("iy1") == "IY"
    assert to_arpabet("") == "sil" and to_arpabet("sp") == "sil" and to_arpabet("SIL") == "sil"
    assert to_arpabet("ʃ", "ipa") == "SH" and to_arpabet("ˈaɪ", "ipa") == "AY"
    assert to_arpabet("tS", "xsampa") == "CH" and to_arpabet("{", "xsampa") == "AE"
    assert to_arpabet("QQ") is None


def test_detect_phone_set_and_unknown_symbols():
    assert detect_phone_set(["HH", "AH0", "L", "OW1"]) == "arpabet"
    assert detect_phone_set(["h", "ə", "l", "oʊ"]) == "ipa"
    assert detect_phone_set(["h", "@", "l", "@U"]) == "xsampa"
    with pytest.raises(InputError, match=r"\['%%'\].*accepted ARPAbet symbols"):
        detect_phone_set(["HH", "%%"])


def test_ipa_word_split_longest_first():
    assert ipa_to_arpabet("həlˈoʊ") == ["HH", "AH", "L", "OW"]
    assert ipa_to_arpabet("tʃˈɜːtʃ") == ["CH", "ER", "CH"]
