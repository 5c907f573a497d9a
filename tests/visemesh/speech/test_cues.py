"""cues: Rhubarb Lip Sync's mouth cues."""

from __future__ import annotations

from tests.visemesh.speech.synthetic_speech import PHONES
from visemesh.speech.cues import rhubarb_cues, rhubarb_tsv


def test_rhubarb_cues():
    cues = rhubarb_cues(PHONES, 0.05)
    assert [c["value"] for c in cues] == ["X", "A", "D", "X"]
    assert rhubarb_tsv(cues).splitlines()[:2] == ["0.00\tX", "0.20\tA"]
