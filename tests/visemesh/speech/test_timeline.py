"""timeline: viseme segments, short-segment merge, keyframes, interpolations."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import InputError
from tests.visemesh.speech.synthetic_speech import PHONES
from visemesh.speech.timeline import (
    INTERPOLATIONS,
    Params,
    keyframes,
    merge_short,
    timeline_weights,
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
