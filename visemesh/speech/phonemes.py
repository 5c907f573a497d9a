"""Phone sets and phoneme -> viseme tables: the paper's Table 1, for every inventory.

Internally every phone is a CMU ARPAbet symbol without stress digits (39 phones, upper case)
or ``"sil"`` for silence, pauses and non-speech noise. Labels and grapheme-to-phoneme output in
IPA or X-SAMPA are mapped onto that set for General American English; the mapping is many to
one (ɑ and ɒ are both AA), which loses nothing a viseme can show.

The tables say which viseme each phone looks like. ``mpeg4`` follows the OVR / MPEG-4 groups
(bilabials PP, labiodentals FF, dentals TH, alveolar stops DD, velars kk, post-alveolars CH,
sibilants SS, nasals and laterals nn, R RR, open vowels aa, front mid E, close front ih,
rounded mid oh, close rounded ou); ``preston-blair`` the ten cartoon mouths of Preston Blair's
*Advanced Animation* (1947); ``rhubarb`` the shapes A-H and X documented by Rhubarb Lip Sync
(D. Wolf, 2016). A user TOML inventory may name a ``base`` table and override rows in a
``[phonemes]`` table (see `viseme_table`).
"""

from __future__ import annotations

import re
import unicodedata
from collections.abc import Mapping, Sequence

from pipeline import InputError

SILENCE = "sil"

# The 39 phones of the CMU Pronouncing Dictionary, the set pocketsphinx's en-us model uses.
ARPABET: tuple[str, ...] = (
    "AA",
    "AE",
    "AH",
    "AO",
    "AW",
    "AY",
    "B",
    "CH",
    "D",
    "DH",
    "EH",
    "ER",
    "EY",
    "F",
    "G",
    "HH",
    "IH",
    "IY",
    "JH",
    "K",
    "L",
    "M",
    "N",
    "NG",
    "OW",
    "OY",
    "P",
    "R",
    "S",
    "SH",
    "T",
    "TH",
    "UH",
    "UW",
    "V",
    "W",
    "Y",
    "Z",
    "ZH",
)
PHONES: tuple[str, ...] = (SILENCE,) + ARPABET

# Labels that mean "no speech sound" in the tools we read (Praat, HTK, MFA, pocketsphinx,
# TIMIT). Spoken noise (MFA "spn") has no phone identity, so it counts as silence too.
SILENCE_LABELS = frozenset(
    {
        "",
        "sil",
        "sp",
        "spn",
        "pau",
        "h#",
        "<sil>",
        "<s>",
        "</s>",
        "[sil]",
        "#",
        "_",
        "silence",
        "noise",
        "<noise>",
        "[noise]",
        "nsn",
    }
)

# IPA (General American as transcribed by CMUdict-derived and eSpeak NG en-us output).
IPA: dict[str, str] = {
    "ɑ": "AA",
    "ɒ": "AA",
    "a": "AA",
    "æ": "AE",
    "ʌ": "AH",
    "ə": "AH",
    "ɐ": "AH",
    "ɔ": "AO",
    "aʊ": "AW",
    "aɪ": "AY",
    "b": "B",
    "tʃ": "CH",
    "t͡ʃ": "CH",
    "ʧ": "CH",
    "d": "D",
    "ð": "DH",
    "ɛ": "EH",
    "e": "EH",
    "ɝ": "ER",
    "ɚ": "ER",
    "ɜ": "ER",
    "eɪ": "EY",
    "f": "F",
    "ɡ": "G",
    "g": "G",
    "h": "HH",
    "ɪ": "IH",
    "ᵻ": "IH",
    "i": "IY",
    "dʒ": "JH",
    "d͡ʒ": "JH",
    "ʤ": "JH",
    "k": "K",
    "l": "L",
    "ɫ": "L",
    "m": "M",
    "n": "N",
    "ŋ": "NG",
    "oʊ": "OW",
    "əʊ": "OW",
    "o": "OW",
    "ɔɪ": "OY",
    "p": "P",
    "ɹ": "R",
    "r": "R",
    "ɾ": "D",
    "s": "S",
    "ʃ": "SH",
    "t": "T",
    "θ": "TH",
    "ʊ": "UH",
    "u": "UW",
    "v": "V",
    "w": "W",
    "j": "Y",
    "z": "Z",
    "ʒ": "ZH",
    "ʔ": "T",
    "x": "HH",
}
_LONGEST_IPA = max(len(k) for k in IPA)  # characters in the longest IPA symbol
# X-SAMPA, the ASCII transliteration of the same symbols.
XSAMPA: dict[str, str] = {
    "A": "AA",
    "Q": "AA",
    "a": "AA",
    "{": "AE",
    "V": "AH",
    "@": "AH",
    "6": "AH",
    "O": "AO",
    "aU": "AW",
    "aI": "AY",
    "b": "B",
    "tS": "CH",
    "d": "D",
    "D": "DH",
    "E": "EH",
    "e": "EH",
    "3`": "ER",
    "@`": "ER",
    "3": "ER",
    "eI": "EY",
    "f": "F",
    "g": "G",
    "h": "HH",
    "I": "IH",
    "i": "IY",
    "dZ": "JH",
    "k": "K",
    "l": "L",
    "5": "L",
    "m": "M",
    "n": "N",
    "N": "NG",
    "oU": "OW",
    "@U": "OW",
    "o": "OW",
    "OI": "OY",
    "p": "P",
    "r\\": "R",
    "r": "R",
    "4": "D",
    "s": "S",
    "S": "SH",
    "t": "T",
    "T": "TH",
    "U": "UH",
    "u": "UW",
    "v": "V",
    "w": "W",
    "j": "Y",
    "z": "Z",
    "Z": "ZH",
    "?": "T",
    "x": "HH",
}
PHONE_SETS = ("arpabet", "ipa", "xsampa")

# Marks that change neither the phone nor the viseme: stress, length, syllabicity, ties.
_IPA_MARKS = "ˈˌːˑ.‿\u0329\u030d\u0361\u035c\u0303\u031a\u02de"
_XSAMPA_MARKS = '"%:=.'

# phone -> viseme, one table per built-in inventory (the paper's Table 1, per inventory).
_MPEG4_GROUPS = {
    "sil": ["sil"],
    "PP": ["P", "B", "M"],
    "FF": ["F", "V"],
    "TH": ["TH", "DH"],
    "DD": ["T", "D"],
    "kk": ["K", "G", "HH"],
    "CH": ["CH", "JH", "SH", "ZH"],
    "SS": ["S", "Z"],
    "nn": ["N", "NG", "L"],
    "RR": ["R", "ER"],
    "aa": ["AA", "AE", "AH", "AW", "AY"],
    "E": ["EH", "EY"],
    "ih": ["IH", "IY", "Y"],
    "oh": ["AO", "OW", "OY"],
    "ou": ["UW", "UH", "W"],
}
_PRESTON_BLAIR_GROUPS = {
    "rest": ["sil"],
    "MBP": ["M", "B", "P"],
    "FV": ["F", "V"],
    "L": ["L", "TH", "DH"],
    "WQ": ["W"],
    "AI": ["AA", "AE", "AH", "AY", "AW"],
    "E": ["EH", "EY", "IH", "IY", "ER"],
    "O": ["AO", "OW", "OY"],
    "U": ["UH", "UW"],
    "etc": ["CH", "D", "G", "HH", "JH", "K", "N", "NG", "R", "S", "SH", "T", "Y", "Z", "ZH"],
}
_RHUBARB_GROUPS = {
    "X": ["sil"],
    "A": ["M", "B", "P"],
    "B": [
        "K",
        "G",
        "S",
        "Z",
        "T",
        "D",
        "N",
        "NG",
        "CH",
        "JH",
        "SH",
        "ZH",
        "TH",
        "DH",
        "HH",
        "Y",
        "IY",
        "R",
    ],
    "C": ["EH", "AE", "AH", "EY", "IH"],
    "D": ["AA", "AW", "AY"],
    "E": ["AO", "ER", "OY"],
    "F": ["UW", "UH", "OW", "W"],
    "G": ["F", "V"],
    "H": ["L"],
}


def _invert(groups: Mapping[str, Sequence[str]]) -> dict[str, str]:
    return {phone: viseme for viseme, phones in groups.items() for phone in phones}


TABLES: dict[str, dict[str, str]] = {
    "mpeg4": _invert(_MPEG4_GROUPS),
    "preston-blair": _invert(_PRESTON_BLAIR_GROUPS),
    "rhubarb": _invert(_RHUBARB_GROUPS),
}


def strip_stress(symbol: str) -> str:
    """``"AH0"`` -> ``"AH"``: CMUdict and MFA mark stress with a trailing digit."""
    return symbol.rstrip("012")


def _clean_ipa(text: str) -> str:
    """``text`` without `_IPA_MARKS`, composed again (NFC) so symbols match the `IPA` keys;
    decomposing first (NFD) exposes marks that precomposed characters carry."""
    bare = "".join(c for c in unicodedata.normalize("NFD", text) if c not in _IPA_MARKS)
    return unicodedata.normalize("NFC", bare)


def to_arpabet(symbol: str, phone_set: str = "arpabet") -> str | None:
    """One phone label in ``phone_set`` as an internal phone, or None if it is not one.

    symbol    : a label such as ``"AH0"``, ``"ʌ"``, ``"V"``; silence labels give ``"sil"``.
    phone_set : "arpabet" (any case, stress digits optional), "ipa" or "xsampa".
    """
    raw = symbol.strip()
    if raw.lower() in SILENCE_LABELS:
        return SILENCE
    if phone_set == "arpabet":
        phone = strip_stress(raw.upper())
        return phone if phone in ARPABET else None
    if phone_set == "ipa":
        return IPA.get(_clean_ipa(raw))
    if phone_set == "xsampa":
        clean = "".join(c for c in raw if c not in _XSAMPA_MARKS)
        return XSAMPA.get(clean)
    raise InputError(f"phone set {phone_set!r} is unknown; use one of {', '.join(PHONE_SETS)}")


def detect_phone_set(symbols: Sequence[str]) -> str:
    """The phone set in which every symbol is valid, trying ARPAbet, then IPA, then X-SAMPA.

    Raises InputError naming the symbols no set accepts.
    """
    for phone_set in PHONE_SETS:
        if all(to_arpabet(s, phone_set) is not None for s in symbols):
            return phone_set
    unknown = sorted({s for s in symbols if all(to_arpabet(s, p) is None for p in PHONE_SETS)})
    raise InputError(
        f"phone labels {unknown[:10]} are not ARPAbet, IPA or X-SAMPA; "
        f"accepted ARPAbet symbols are {' '.join(PHONES)}"
    )


def ipa_to_arpabet(text: str) -> list[str]:
    """Split an IPA transcription of one word into internal phones, longest symbol first.

    text : e.g. eSpeak NG's ``"həlˈoʊ"``. Unknown characters are skipped: a grapheme-to-phoneme
           fallback should give a usable pronunciation rather than none.
    """
    clean = _clean_ipa(text)
    phones, i = [], 0
    while i < len(clean):
        for size in range(_LONGEST_IPA, 0, -1):
            phone = IPA.get(clean[i : i + size])
            if phone is not None:
                phones.append(phone)
                i += size
                break
        else:
            i += 1
    return phones


def viseme_table(
    inventory: str,
    visemes: Sequence[str],
    base: str | None = None,
    overrides: Mapping[str, Sequence[str]] | None = None,
) -> dict[str, str]:
    """phone -> viseme for every internal phone (``PHONES``).

    inventory : a built-in name (`TABLES`) or, for a user inventory, its file name (messages).
    visemes   : the inventory's visemes, in order.
    base      : for a user inventory, the built-in table it starts from.
    overrides : viseme -> phones, rows that replace the base's (a user TOML's ``[phonemes]``).
    Raises InputError if a phone is left without a viseme or a row names an unknown viseme.
    """
    table = dict(TABLES.get(base or inventory, {}))
    for viseme, phones in sorted((overrides or {}).items()):
        if viseme not in visemes:
            raise InputError(
                f"{inventory}: [phonemes] names viseme {viseme!r}, which is not in "
                f"visemes {list(visemes)}"
            )
        for symbol in phones:
            phone = to_arpabet(symbol)
            if phone is None:
                raise InputError(
                    f"{inventory}: [phonemes] {viseme} lists {symbol!r}, not an "
                    f"ARPAbet phone; use one of {' '.join(PHONES)}"
                )
            table[phone] = viseme
    missing = [p for p in PHONES if p not in table]
    if missing:
        raise InputError(
            f"{inventory}: phones {' '.join(missing)} have no viseme; add them to "
            f'[phonemes] or set base = "mpeg4"'
        )
    return {p: table[p] for p in PHONES}


def normalise_word(word: str) -> str:
    """A transcript token as a dictionary key: lower case, outer punctuation removed."""
    return re.sub(r"^[^\w']+|[^\w']+$", "", word.lower())
