"""render: the stage (synthetic data of the contracts' shapes); the library's tests are in
tests/visemesh/rendering/."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline import InputError, StageContext
from stages import render
from tests import synthetic_face as sf
from tests.visemesh.rendering.helpers import decode_png, uniform_textures

VISEMES = ("sil", "PP", "aa")


# -- the stage ---------------------------------------------------------------------------------


def run_stage(tmp_path: Path, inputs: dict, out: str, **params) -> Path:
    ctx = StageContext.for_test(
        render.STAGE,
        tmp_path / out,
        inputs=inputs,
        settings={"render.fps": 30, "render.size": (48, 40)},
        items={"visemes": VISEMES},
    )
    render.run(ctx, render.Params(**params))
    return tmp_path / out


def test_stage_writes_png_frames_independent_of_chunking(tmp_path, monkeypatch):
    data = sf.face(n_visemes=3, grid=10, texture_px=16)
    inputs = sf.write_inputs(data, tmp_path / "in", VISEMES, sf.sine_weights(7, 3))
    a = run_stage(tmp_path, inputs, "a")
    monkeypatch.setattr(render, "CHUNK_FRAMES", 3)
    b = run_stage(tmp_path, inputs, "b")
    names = sorted(p.name for p in (a / "frames").iterdir())
    assert names == [f"frame_{i:05d}.png" for i in range(7)]
    for name in names:
        assert (a / "frames" / name).read_bytes() == (b / "frames" / name).read_bytes()
    img = decode_png((a / "frames" / names[0]).read_bytes(), tmp_path)
    assert img.shape == (40, 48, 3)
    report = json.loads((a / "render.json").read_text())
    assert (
        report["frames"] == 7 and report["size"] == [48, 40] and report["visemes"] == list(VISEMES)
    )
    assert (a / "render.json").read_bytes() == (b / "render.json").read_bytes()


def test_stage_rejects_mismatched_weights_and_missing_texture(tmp_path):
    data = sf.face(n_visemes=3, grid=6, texture_px=8)
    inputs = sf.write_inputs(data, tmp_path / "in", VISEMES, np.full((2, 2), 0.5, np.float32))
    with pytest.raises(InputError, match="do not match the 3 fitted visemes"):
        run_stage(tmp_path, inputs, "bad_weights")
    inputs = sf.write_inputs(data, tmp_path / "in2", VISEMES, sf.sine_weights(2, 3))
    del inputs["textures"]["PP"]
    with pytest.raises(InputError, match=r"no texture for viseme\(s\) \['PP'\]"):
        run_stage(tmp_path, inputs, "no_texture")


def test_stage_exr_frames_are_linear(tmp_path):
    import OpenImageIO as oiio

    data = sf.face(n_visemes=3, grid=6, texture_px=8)
    data["textures"] = uniform_textures([(0.2, 0.2, 0.2)] * 3, px=8)
    inputs = sf.write_inputs(data, tmp_path / "in", VISEMES, sf.sine_weights(1, 3))
    out = run_stage(
        tmp_path, inputs, "exr", frame_format="exr", texture_format="float16", samples=0
    )
    buf = oiio.ImageBuf(str(out / "frames" / "frame_00000.exr"))
    px = buf.get_pixels(oiio.FLOAT)
    assert px.shape == (40, 48, 3)
    assert px[20, 24, 0] == pytest.approx(0.2, abs=2e-3)


# -- speed paths keep the bytes -------------------------------------------------------------------


def test_stage_bytes_repeat_and_do_not_depend_on_chunks_with_msaa(tmp_path, monkeypatch):
    data = sf.face(n_visemes=3, grid=10, texture_px=16)
    inputs = sf.write_inputs(data, tmp_path / "in", VISEMES, sf.sine_weights(9, 3))
    a = run_stage(tmp_path, inputs, "a", samples=4)
    again = run_stage(tmp_path, inputs, "again", samples=4)
    monkeypatch.setattr(render, "CHUNK_FRAMES", 2)
    b = run_stage(tmp_path, inputs, "b", samples=4)
    for i in range(9):
        name = f"frame_{i:05d}.png"
        ref = (a / "frames" / name).read_bytes()
        assert ref == (again / "frames" / name).read_bytes() == (b / "frames" / name).read_bytes()
