"""Readers for manual phone segmentations, checked and mapped onto the internal phone set;
and `write_textgrid`, the one TextGrid writer (timeline's cues, the demo's speech labels).

Formats (chosen by file suffix):

- Praat TextGrid (``.TextGrid``, long or short text format, read with praatio): the tier named
  ``phones`` / ``phone`` / ``phonemes`` / ``segments`` or else the only interval tier; a
  ``words`` tier, if present, names the word of each phone.
- Audacity label track (``.txt``): ``start<TAB>end<TAB>label`` in seconds; spectral-selection
  lines (starting with a backslash) are skipped.
- HTK / HTS label (``.lab``): ``start end label`` in units of 100 ns; an HTS full-context
  label ``a^b-c+d=e@...`` gives its centre phone ``c``.
- JSON (``.json``): a list of ``{"start_s", "end_s", "phone"[, "word"]}`` or an object with
  such a list under ``"phones"`` (visemesh's own phones.json and the shared data's format).

Labels may be ARPAbet (with or without stress digits), IPA or X-SAMPA (`visemesh.speech.phonemes`);
``phone_set="auto"`` picks the first set that accepts every label. Every problem is one
InputError naming the file and line (or tier and interval).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from pipeline import InputError
from visemesh.speech.phonemes import PHONE_SETS, PHONES, SILENCE, detect_phone_set, to_arpabet

LABEL_FORMATS = {".textgrid": "textgrid", ".txt": "audacity", ".lab": "htk", ".json": "json"}
PHONE_TIERS = ("phones", "phone", "phonemes", "phoneme", "segments")
HTK_UNIT_S = 1e-7
# Boundaries closer than this are the same boundary: label tools round to 1 ms or 10 ms.
TOLERANCE_S = 0.0005


@dataclass(frozen=True)
class Label:
    """One interval as read, before mapping: times in seconds, where = "line 3" or similar."""

    start_s: float
    end_s: float
    label: str
    word: str | None
    where: str


def read_labels(path: Path, duration_s: float | None = None, phone_set: str = "auto") -> list[dict]:
    """A label file as contiguous phones ``{"start_s", "end_s", "phone", "word"}``.

    path       : a label file (see the module docstring for formats).
    duration_s : the audio's duration; labels past it (beyond 10 ms) are an error, and the
                 last gap up to it becomes silence.
    phone_set  : "auto", "arpabet", "ipa" or "xsampa".
    Gaps become ``"sil"``; adjacent silences merge. A file without a single interval is an
    InputError, like every malformed one.
    """
    path = Path(path)
    kind = LABEL_FORMATS.get(path.suffix.lower())
    if kind is None:
        raise InputError(
            f"{path}: unknown label format {path.suffix!r}; use one of "
            f"{', '.join(sorted(LABEL_FORMATS))}"
        )
    try:
        text = path.read_text(encoding="utf-8-sig") if kind != "textgrid" else None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(
            f"{path}: cannot read the labels ({exc}); save them as UTF-8 text"
        ) from None
    reader = {
        "textgrid": lambda: read_textgrid(path),
        "audacity": lambda: parse_audacity(text),
        "htk": lambda: parse_htk(text),
        "json": lambda: parse_json(text),
    }[kind]
    try:
        labels = reader()
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    if not labels:
        raise InputError(
            f"{path}: no labelled intervals in the file; label the phones, or "
            f"remove the labels key to segment the speech automatically"
        )
    return normalise(labels, path, duration_s, phone_set)


def read_textgrid(path: Path) -> list[Label]:
    """The phone tier of a Praat TextGrid, with words from a ``words`` tier if there is one."""
    from praatio import textgrid

    try:
        grid = textgrid.openTextgrid(str(path), includeEmptyIntervals=True)
    except Exception as exc:  # praatio raises several types for malformed files
        detail = " ".join(str(exc).split()) or type(exc).__name__  # the message is one line
        raise InputError(
            f"not a readable TextGrid ({detail}); save it from Praat as a text file"
        ) from None
    names = [n for n in grid.tierNames if grid.getTier(n).tierType == "IntervalTier"]
    chosen = next((n for n in names if n.lower() in PHONE_TIERS), None)
    if chosen is None and len(names) == 1:
        chosen = names[0]
    if chosen is None:
        raise InputError(
            f"no phone tier: interval tiers are {names}; name the phone tier "
            f"one of {', '.join(PHONE_TIERS)}"
        )
    words_tier = next((n for n in names if n.lower() in ("words", "word")), None)
    words = (
        []
        if words_tier is None
        else [
            (e.start, e.end, e.label) for e in grid.getTier(words_tier).entries if e.label.strip()
        ]
    )
    out = []
    for i, entry in enumerate(grid.getTier(chosen).entries, start=1):
        middle = (entry.start + entry.end) / 2
        word = next((w for s, e, w in words if s <= middle < e), None)
        out.append(
            Label(
                float(entry.start),
                float(entry.end),
                entry.label,
                word,
                f"tier {chosen!r} interval {i}",
            )
        )
    return out


def write_textgrid(
    path: Path, tiers: Sequence[tuple[str, Sequence[tuple[float, float, str]]]], duration_s: float
) -> None:
    """A Praat TextGrid (long text format) with one interval tier per ``(name, intervals)``,
    in order, each spanning 0..``duration_s``.

    intervals : ``(start_s, end_s, label)`` in time order, none empty (praatio refuses
                end <= start); the gaps between them are written as blank intervals.
    """
    from praatio import textgrid

    grid = textgrid.Textgrid()
    for name, intervals in tiers:
        grid.addTier(textgrid.IntervalTier(name, list(intervals), 0.0, duration_s))
    grid.save(str(path), format="long_textgrid", includeBlankSpaces=True)


def parse_audacity(text: str) -> list[Label]:
    """Audacity's label track export: ``start<TAB>end<TAB>label`` per line, seconds."""
    out = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.startswith("\\"):
            continue
        fields = line.split("\t")
        if len(fields) < 2:
            fields = line.split()
        try:
            start, end = float(fields[0]), float(fields[1])
        except (ValueError, IndexError):
            raise InputError(
                f"line {number}: expected 'start<TAB>end<TAB>label' in seconds, got {line!r}"
            ) from None
        label = fields[2].strip() if len(fields) > 2 else ""
        out.append(Label(start, end, label, None, f"line {number}"))
    return out


def parse_htk(text: str) -> list[Label]:
    """HTK/HTS ``.lab``: ``start end label`` in 100 ns units; full-context labels allowed."""
    out = []
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0] == "#":
            continue
        if len(fields) < 3:
            raise InputError(
                f"line {number}: expected 'start end label' in 100 ns units, got {line!r}"
            )
        try:
            start, end = int(fields[0]) * HTK_UNIT_S, int(fields[1]) * HTK_UNIT_S
        except ValueError:
            raise InputError(
                f"line {number}: times must be integers in 100 ns units, got {line!r}"
            ) from None
        label = fields[2]
        if "-" in label and "+" in label:  # HTS full context: the phone sits between - and +
            label = label.split("-", 1)[1].split("+", 1)[0]
        word = fields[4] if len(fields) > 4 else None
        out.append(Label(start, end, label, word, f"line {number}"))
    return out


def parse_json(text: str) -> list[Label]:
    """A list of ``{"start_s", "end_s", "phone"[, "word"]}``, or an object with ``"phones"``."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON (line {exc.lineno}: {exc.msg})") from None
    if isinstance(data, dict):
        data = data.get("phones")
    if not isinstance(data, list):
        raise InputError(
            'expected a list of {"start_s", "end_s", "phone"} or an object with a "phones" list'
        )
    out = []
    for i, row in enumerate(data):
        try:
            out.append(
                Label(
                    float(row["start_s"]),
                    float(row["end_s"]),
                    str(row["phone"]),
                    row.get("word"),
                    f"phones[{i}]",
                )
            )
        except (KeyError, TypeError, ValueError):
            raise InputError(
                f'phones[{i}]: expected {{"start_s", "end_s", "phone"}} with '
                f"numeric times, got {row!r}"
            ) from None
    return out


def normalise(
    labels: list[Label], source: Path | str, duration_s: float | None, phone_set: str = "auto"
) -> list[dict]:
    """Check intervals, map labels to internal phones, fill gaps with silence, merge silences.

    Raises InputError for a negative or empty interval, an overlap, an interval past the end
    of the audio, or a label not in the phone set; each names ``source`` and the interval.
    """
    if phone_set != "auto" and phone_set not in PHONE_SETS:
        raise InputError(
            f"{source}: phone_set {phone_set!r} is unknown; use auto or one of "
            f"{', '.join(PHONE_SETS)}"
        )
    labels = sorted(labels, key=lambda r: (r.start_s, r.end_s))
    for label in labels:
        if label.start_s < 0 or label.end_s < label.start_s:
            raise InputError(
                f"{source}: {label.where}: interval {label.start_s:.3f}-"
                f"{label.end_s:.3f} s is negative or reversed; fix its times"
            )
        if duration_s is not None and label.end_s > duration_s + 0.01:
            raise InputError(
                f"{source}: {label.where}: interval ends at {label.end_s:.3f} s, "
                f"past the end of the audio ({duration_s:.3f} s); the labels "
                f"belong to another recording or need trimming"
            )
    for before, after in zip(labels, labels[1:]):
        if after.start_s < before.end_s - TOLERANCE_S:
            raise InputError(
                f"{source}: {after.where}: interval {after.start_s:.3f}-"
                f"{after.end_s:.3f} s overlaps {before.where} ({before.start_s:.3f}-"
                f"{before.end_s:.3f} s); make the intervals consecutive"
            )
    symbols = [r.label for r in labels]
    if phone_set == "auto":
        try:
            phone_set = detect_phone_set(symbols)
        except InputError:
            phone_set = "arpabet"  # report the first bad label against ARPAbet below
    phones: list[dict] = []
    cursor = 0.0
    for label in labels:
        phone = to_arpabet(label.label, phone_set)
        if phone is None:
            raise InputError(
                f"{source}: {label.where}: {label.label!r} is not a {phone_set} "
                f"phone; accepted (ARPAbet, stress digits optional): "
                f"{' '.join(PHONES)}"
            )
        if label.start_s > cursor + TOLERANCE_S:
            _append(phones, cursor, label.start_s, SILENCE, None)
        _append(
            phones,
            max(label.start_s, cursor),
            label.end_s,
            phone,
            None if phone == SILENCE else label.word,
        )
        cursor = max(cursor, label.end_s)
    if duration_s is not None and duration_s > cursor + TOLERANCE_S:
        _append(phones, cursor, duration_s, SILENCE, None)
    return phones


def _append(phones: list[dict], start_s: float, end_s: float, phone: str, word: str | None) -> None:
    if end_s - start_s <= TOLERANCE_S / 10:
        return
    if phones and phone == SILENCE and phones[-1]["phone"] == SILENCE:
        phones[-1]["end_s"] = round(end_s, 6)
        return
    phones.append(
        {"start_s": round(start_s, 6), "end_s": round(end_s, 6), "phone": phone, "word": word}
    )
