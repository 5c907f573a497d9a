"""Label readers: TextGrid, Audacity, HTK/HTS, JSON; phone sets; validation errors."""

from __future__ import annotations

import json

import pytest

from pipeline import InputError
from tests.conftest import shared_data
from visemesh.speech.labels import read_labels

AUDACITY = "0.000\t0.100\tsil\n0.100\t0.180\tHH\n0.180\t0.300\tAH0\n\\\t0\t0\n0.350\t0.500\tL\n"


def test_audacity_gap_becomes_silence_and_stress_is_dropped(tmp_path):
    path = tmp_path / "l.txt"
    path.write_text(AUDACITY, encoding="utf-8")
    phones = read_labels(path, duration_s=0.6)
    assert [p["phone"] for p in phones] == ["sil", "HH", "AH", "sil", "L", "sil"]
    assert phones[3] == {"start_s": 0.3, "end_s": 0.35, "phone": "sil", "word": None}
    assert phones[-1]["end_s"] == 0.6
    assert read_labels(path, 0.6) == phones  # deterministic


def test_htk_units_and_full_context(tmp_path):
    path = tmp_path / "l.lab"
    path.write_text(
        "0 1000000 pau\n1000000 2500000 x^pau-m+aa=t@1\n2500000 4000000 aa\n", encoding="utf-8"
    )
    phones = read_labels(path, duration_s=0.4)
    assert [(p["phone"], p["start_s"], p["end_s"]) for p in phones] == [
        ("sil", 0.0, 0.1),
        ("M", 0.1, 0.25),
        ("AA", 0.25, 0.4),
    ]


def test_json_ipa_and_xsampa(tmp_path):
    path = tmp_path / "l.json"
    rows = [
        {"start_s": 0.0, "end_s": 0.1, "phone": "h"},
        {"start_s": 0.1, "end_s": 0.2, "phone": "ə"},
        {"start_s": 0.2, "end_s": 0.3, "phone": "oʊ", "word": "ho"},
    ]
    path.write_text(json.dumps(rows), encoding="utf-8")
    assert [p["phone"] for p in read_labels(path, 0.3)] == ["HH", "AH", "OW"]
    rows[1]["phone"], rows[2]["phone"] = "@", "@U"
    path.write_text(json.dumps({"phones": rows}), encoding="utf-8")
    assert [p["phone"] for p in read_labels(path, 0.3, phone_set="xsampa")] == ["HH", "AH", "OW"]


@pytest.mark.parametrize(
    "text, message",
    [
        (
            "0.0\t0.2\tAA\n0.1\t0.3\tB\n",
            r"l\.txt: line 2: interval 0\.100-0\.300 s overlaps line 1",
        ),
        ("0.3\t0.2\tAA\n", r"line 1: interval 0\.300-0\.200 s is negative or reversed"),
        (
            "0.0\t0.2\tAA\n0.2\t0.9\tB\n",
            r"line 2: interval ends at 0\.900 s, past the end of the audio",
        ),
        ("0.0\t0.2\tAA\n0.2\t0.3\tQX\n", r"line 2: 'QX' is not a arpabet phone; accepted .*AA AE"),
        ("zero\t0.2\tAA\n", r"line 1: expected 'start<TAB>end<TAB>label'"),
    ],
)
def test_validation_errors_name_file_and_line(tmp_path, text, message):
    path = tmp_path / "l.txt"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(InputError, match=message):
        read_labels(path, duration_s=0.5)


def test_unknown_format(tmp_path):
    with pytest.raises(InputError, match="unknown label format '.csv'"):
        read_labels(tmp_path / "l.csv")


@pytest.mark.shared_data("speech")
def test_mfa_textgrid_matches_its_normalised_json():
    folder = shared_data("speech", "mfa")
    meta = json.loads((folder / "acoustic_corpus.phones.json").read_text(encoding="utf-8"))
    phones = read_labels(folder / "acoustic_corpus.TextGrid", meta["duration_s"])
    assert [p["phone"] for p in phones] == [p["phone"] for p in meta["phones"]]
    assert phones[1]["word"] == "this"
    assert abs(phones[-1]["end_s"] - meta["duration_s"]) < 1e-6
