"""template stage: the built-in template's bytes, run after run."""

from __future__ import annotations

import numpy as np

from pipeline import StageContext
from stages.template import STAGE, Params


def test_stage_bytes_are_deterministic(tmp_path):
    out = []
    for d in ("a", "b"):
        ctx = StageContext.for_test(STAGE, tmp_path / d, inputs={"mesh": "builtin:generic-face"})
        STAGE.run(ctx, Params())
        out.append((tmp_path / d / "template.npz").read_bytes())
        with np.load(tmp_path / d / "template.npz") as z:
            assert {"vertices", "faces", "part", "landmarks"} <= set(z.files)
    assert out[0] == out[1]
