"""timeline: viseme segments, short-segment merge, keyframes, interpolations."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import InputError
from tests.visemesh.speech.synthetic_speech import PHONES
from visemesh.speech.cues import rhubarb_cues
from visemesh.speech.phonemes import PHONES as PHONES_ALL
from visemesh.speech.timeline import (
    INTERPOLATIONS,
    Params,
    keyframe_weights,
    keyframes,
    merge_short,
    missed_closures,
    timeline_weights,
    viseme_segments,
)
from visemesh.speech.visemes import INVENTORIES, inventory_table

VISEMES = list(INVENTORIES["mpeg4"])
TABLE = inventory_table("mpeg4")[2]


@pytest.mark.parametrize("method", sorted(INTERPOLATIONS))
def test_weights_shape_rows_sum_to_one(method):
    weights, keys, _ = timeline_weights(PHONES, TABLE, VISEMES, 30, method, Params())
    assert weights.shape == (30, 15) and weights.dtype == np.float32
    assert np.allclose(weights.sum(axis=1), 1, atol=1e-6) and weights.min() >= 0
    assert [k["viseme"] for k in keys] == ["sil", "PP", "aa", "sil"]


def test_sine_is_the_paper_interpolation_and_one_hot_at_keyframes():
    weights, keys, _ = timeline_weights(PHONES, TABLE, VISEMES, 30, "sine", Params())
    assert [k["frame"] for k in keys] == [0, 6, 9, 18]
    for k in keys:
        assert weights[k["frame"], VISEMES.index(k["viseme"])] == 1.0
    pp, aa = VISEMES.index("PP"), VISEMES.index("aa")
    u = 1 / 3  # frame 7 between keyframes 6 and 9
    assert weights[7, aa] == pytest.approx((1 - np.cos(np.pi * u)) / 2, abs=1e-6)
    assert weights[7, pp] == pytest.approx(1 - weights[7, aa], abs=1e-6)
    linear, _, _ = timeline_weights(PHONES, TABLE, VISEMES, 30, "linear", Params())
    assert linear[7, aa] == pytest.approx(u, abs=1e-6)


def test_short_segment_is_merged_not_flickered():
    phones = [
        dict(PHONES[0]),
        {"start_s": 0.2, "end_s": 0.21, "phone": "T", "word": "x"},
        {"start_s": 0.21, "end_s": 1.0, "phone": "AA", "word": "x"},
    ]
    segs = merge_short(
        [
            {
                "start_s": p["start_s"],
                "end_s": p["end_s"],
                "viseme": TABLE[p["phone"]],
                "phones": [p["phone"]],
            }
            for p in phones
        ],
        0.05,
    )
    assert [s["viseme"] for s in segs] == ["sil", "aa"] and segs[1]["phones"] == ["T", "AA"]
    assert [k["frame"] for k in keyframes(segs, 30)] == [0, 6]


def test_cohen_massaro_coarticulates():
    weights, _, _ = timeline_weights(PHONES, TABLE, VISEMES, 30, "cohen-massaro", Params())
    aa = VISEMES.index("aa")
    assert 0 < weights[5, aa] < weights[12, aa]  # anticipation before the vowel starts
    assert 9 <= int(np.argmax(weights[:, aa])) < 18 and weights[:, aa].max() > 0.8


def test_bad_inputs():
    with pytest.raises(InputError, match="interpolation 'bezier' is unknown"):
        timeline_weights(PHONES, TABLE, VISEMES, 30, "bezier", Params())
    with pytest.raises(InputError, match="phone 'XX' at 0.000 s"):
        timeline_weights(
            [{"start_s": 0, "end_s": 1, "phone": "XX"}], TABLE, VISEMES, 30, "sine", Params()
        )


def _phones(*spec: tuple[str, float]) -> list[dict]:
    """Contiguous phones from (phone, duration_s) pairs, from t = 0."""
    out, t = [], 0.0
    for phone, length in spec:
        out.append({"start_s": t, "end_s": t + length, "phone": phone, "word": "w"})
        t += length
    return out


# "speak": the 37 ms P shares its frame with the vowel after it; "from a": F, R, AH, M, AH in a
# breath; two closures in one frame; a closure shorter than a frame between two vowels.
CLOSURE_CASES = {
    "speak": _phones(("sil", 0.2), ("S", 0.09), ("P", 0.037), ("IY", 0.12), ("K", 0.08)),
    "from a": _phones(
        ("sil", 0.1), ("F", 0.06), ("R", 0.04), ("AH", 0.03), ("M", 0.05), ("AH", 0.2)
    ),
    "m-f": _phones(("sil", 0.1), ("AA", 0.1), ("M", 0.02), ("F", 0.02), ("AA", 0.2)),
    "short b": _phones(("sil", 0.1), ("AA", 0.11), ("B", 0.012), ("AA", 0.2), ("sil", 0.1)),
}


def _user_inventory(tmp_path):
    path = tmp_path / "inv.toml"
    rows = {
        "open": [p for p in PHONES_ALL[1:] if p not in ("M", "B", "P")],
        "closed": ["M", "B", "P"],
    }
    body = "\n".join(f"{k} = {v!r}".replace("'", '"') for k, v in rows.items())
    path.write_text(f'visemes = ["rest", "open", "closed"]\n[phonemes]\n{body}\n', encoding="utf-8")
    return path


@pytest.mark.parametrize("inventory", ["mpeg4", "preston-blair", "rhubarb", "user"])
@pytest.mark.parametrize("method", sorted(INTERPOLATIONS))
@pytest.mark.parametrize("fps", [24, 30, 60])
def test_every_closure_reaches_full_weight(inventory, method, fps, tmp_path):
    visemes, _, table = inventory_table(
        _user_inventory(tmp_path) if inventory == "user" else inventory
    )
    for name, phones in CLOSURE_CASES.items():
        weights, keys, _ = timeline_weights(phones, table, list(visemes), fps, method, Params())
        assert missed_closures(phones, weights, table, list(visemes), fps) == [], (name, keys)
        assert np.allclose(weights.sum(axis=1), 1, atol=1e-6)


def test_the_old_rule_missed_them():
    """The paper's rule alone (a keyframe per segment start, the later winning a shared frame,
    short segments merged) drops the P of "speak" at 30 frames/s: the check can fail."""
    phones = CLOSURE_CASES["speak"]
    weights, _, _ = timeline_weights(phones, TABLE, VISEMES, 30, "sine", Params())
    no_closures = merge_short([dict(s, closures=[]) for s in viseme_segments(phones, TABLE)], 0.05)
    old = keyframe_weights(
        keyframes(no_closures, 30), len(weights), VISEMES, INTERPOLATIONS["sine"]
    )
    assert [p["phone"] for p in missed_closures(phones, old, TABLE, VISEMES, 30)] == ["P"]
    assert missed_closures(phones, weights, TABLE, VISEMES, 30) == []


def test_every_bilabial_is_an_a_cue():
    for name, phones in CLOSURE_CASES.items():
        cues = rhubarb_cues(phones, 1.5 / 30)
        for p in phones:
            if p["phone"] in ("P", "B", "M"):
                assert any(
                    c["value"] == "A"
                    and c["start"] <= round(p["end_s"], 2)
                    and c["end"] >= round(p["start_s"], 2)
                    for c in cues
                ), (name, p, cues)
