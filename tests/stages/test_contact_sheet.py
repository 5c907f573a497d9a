"""contact_sheet stage: tiles, captions, determinism."""

from __future__ import annotations

import json

import numpy as np

from pipeline import StageContext
from stages import contact_sheet as S
from visemesh.texture import images


def test_run_lays_out_every_viseme(tmp_path):
    visemes = ("sil", "aa", "ou")
    textures, colour, bakes = {}, {}, {}
    for i, v in enumerate(visemes):
        textures[v] = tmp_path / f"{v}.png"
        images.write_png(textures[v], np.full((64, 64, 3), 60 * i, np.uint8))
        colour[v] = tmp_path / f"{v}.colour.json"
        colour[v].write_text(
            json.dumps({"de2000_before": {"mean": 12.0}, "de2000_after": {"mean": 0.8}})
        )
        bakes[v] = tmp_path / f"{v}.bake.json"
        bakes[v].write_text(json.dumps({"seen_fraction": 0.5}))
    outs = []
    for name in ("a", "b"):
        ctx = StageContext.for_test(
            S.STAGE,
            tmp_path / name,
            items={"visemes": visemes},
            inputs={"textures": textures, "colour": colour, "bake_reports": bakes},
        )
        S.STAGE.run(ctx, S.Params(tile_px=32, columns=2))
        outs.append((tmp_path / name / "contact_sheet.png").read_bytes())
    assert outs[0] == outs[1]
    sheet = images.read_exr(tmp_path / "a" / "contact_sheet.png")
    assert sheet.shape[:2] == (2 * (32 + 36), 2 * 32)
