"""timeline: the stage's outputs and its coverage check."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline import InputError, StageContext
from stages.timeline import STAGE, Params
from tests.visemesh.speech.synthetic_speech import PHONES
from visemesh.speech.visemes import INVENTORIES

VISEMES = list(INVENTORIES["mpeg4"])


def run_stage(tmp_path, name, visemes=tuple(VISEMES), inventory="mpeg4"):
    (tmp_path / "phones.json").write_text(json.dumps(PHONES), encoding="utf-8")
    ctx = StageContext.for_test(
        STAGE,
        tmp_path / name,
        inputs={"phones": tmp_path / "phones.json", "inventory": inventory},
        settings={"render.fps": 30, "render.interpolation": "sine"},
        items={"visemes": visemes},
    )
    STAGE.run(ctx, Params())
    return tmp_path / name


def test_stage_outputs_are_deterministic(tmp_path):
    a, b = run_stage(tmp_path, "a"), run_stage(tmp_path, "b")
    for rel in STAGE.outputs.values():
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    timeline = json.loads((a / "timeline.json").read_text(encoding="utf-8"))
    assert timeline["n_frames"] == 30 and timeline["keyframes"][1]["phones"] == ["M"]
    assert np.load(a / "weights.npy").shape == (30, 15)
    cues = json.loads((a / "mouth_cues.json").read_text(encoding="utf-8"))
    assert cues["mouthCues"][1] == {"start": 0.2, "end": 0.3, "value": "A"}
    assert '"visemes"' in (a / "visemes.TextGrid").read_text(encoding="utf-8")


def test_stage_checks_coverage(tmp_path):
    with pytest.raises(InputError, match=r"missing .*FF \(F V\)"):
        run_stage(tmp_path, "c", visemes=tuple(v for v in VISEMES if v != "FF"))
