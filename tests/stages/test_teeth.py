"""teeth: the upper teeth's colours pooled over the open visemes; texture: put on each open one."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline import StageContext
from stages import teeth, texture
from visemesh.formats import write_npz
from visemesh.registration.generic_face import SKIN, UPPER_TEETH
from visemesh.texture.images import read_exr, read_png, write_exr, write_png

SIZE = 32
WHITE, RED = (0.8, 0.8, 0.75), (0.5, 0.1, 0.1)


def write_case(tmp_path: Path, openings_mm: dict[str, float], teeth_colours: dict) -> dict:
    """Per viseme a fitted mesh of two quads (upper teeth on u < 0.45, skin beyond) whose
    inner-lip midpoints (iBUG 62, 66: vertices 0 and 1 moved apart) are `openings_mm` apart,
    and a baked texture: the teeth in `teeth_colours[v]`, the skin grey."""
    uv = np.array(
        [[0, 0], [0.45, 0], [0.45, 1], [0, 1], [0.45, 0], [1, 0], [1, 1], [0.45, 1]], np.float32
    )
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]], np.int32)
    part = np.array([UPPER_TEETH] * 4 + [SKIN] * 4, np.uint8)
    landmarks = np.zeros(68, np.int64)
    landmarks[62], landmarks[66] = 4, 5
    write_npz(
        tmp_path / "atlas.npz",
        {"uv": uv, "faces_uv": faces, "vertex_of_uv": np.arange(8, dtype=np.int64)},
    )
    case = {"fitted": {}, "textures": {}, "coverages": {}}
    for v, mm in openings_mm.items():
        vertices = np.c_[uv, np.zeros(8)].astype(np.float32) * 0.05
        vertices[5] = vertices[4] + [0.0, -mm * 1e-3, 0.0]
        write_npz(
            tmp_path / f"{v}.npz",
            {"vertices": vertices, "faces": faces, "part": part, "landmarks": landmarks},
        )
        image = np.full((SIZE, SIZE, 3), 0.3, np.float32)
        image[:, : int(0.45 * SIZE)] = teeth_colours[v]
        write_exr(tmp_path / f"{v}.exr", image, half=True)
        write_png(tmp_path / f"{v}.coverage.png", np.full((SIZE, SIZE, 1), 64, np.uint8))
        case["fitted"][v] = tmp_path / f"{v}.npz"
        case["textures"][v] = tmp_path / f"{v}.exr"
        case["coverages"][v] = tmp_path / f"{v}.coverage.png"
    return case


def run_teeth(tmp_path: Path, case: dict, visemes: tuple[str, ...]) -> Path:
    out = tmp_path / "teeth"
    ctx = StageContext.for_test(
        teeth.STAGE,
        out,
        inputs={
            "textures": case["textures"],
            "fitted": case["fitted"],
            "atlas": tmp_path / "atlas.npz",
        },
        settings={"render.texture_px": SIZE},
        items={"visemes": visemes},
    )
    teeth.run(ctx, teeth.Params())
    return out


def run_texture(tmp_path: Path, case: dict, teeth_out: Path, viseme: str) -> Path:
    out = tmp_path / f"texture_{viseme}"
    ctx = StageContext.for_test(
        texture.STAGE,
        out,
        item=viseme,
        inputs={
            "baked": case["textures"][viseme],
            "coverage": case["coverages"][viseme],
            "fitted": case["fitted"][viseme],
            "teeth": teeth_out / "teeth.exr",
            "teeth_known": teeth_out / "teeth_known.png",
        },
        settings={"render.texture_px": SIZE},
    )
    texture.run(ctx, texture.Params())
    return out


def test_open_visemes_share_the_teeth_most_of_them_saw_and_closed_ones_keep_their_own(tmp_path):
    """Three open visemes, two of whose photos saw white teeth and one lip-red ones (its photo,
    from above, saw lip there), and a closed one with lip-red teeth: the pool is white, from the
    open three only; the red open one takes it, the closed one keeps its own, bit for bit."""
    visemes = ("sil", "E", "aa", "RR")
    case = write_case(
        tmp_path,
        {"sil": 0.5, "E": 12.0, "aa": 20.0, "RR": 9.0},
        {"sil": RED, "E": WHITE, "aa": WHITE, "RR": RED},
    )
    out = run_teeth(tmp_path, case, visemes)
    report = json.loads((out / "teeth.json").read_text())
    assert report["pooled_from"] == ["E", "aa", "RR"]
    pooled = read_exr(out / "teeth.exr")
    known = read_png(out / "teeth_known.png")[..., 0] > 127
    assert known[:, : int(0.45 * SIZE) - 1].all() and not known[:, int(0.45 * SIZE) + 1 :].any()
    assert np.allclose(pooled[known], WHITE, atol=2e-3)
    rr = read_exr(run_texture(tmp_path, case, out, "RR") / "texture.exr")
    assert np.allclose(rr[known], WHITE, atol=2e-3)
    assert np.allclose(rr[:, int(0.45 * SIZE) + 2 :], 0.3, atol=2e-3)  # the skin untouched
    sil = run_texture(tmp_path, case, out, "sil") / "texture.exr"
    assert np.array_equal(read_exr(sil), read_exr(case["textures"]["sil"]))
    assert json.loads((sil.parent / "texture.json").read_text())["pooled_teeth_texels"] == 0


def test_no_open_mouth_pools_nothing(tmp_path):
    visemes = ("sil", "PP")
    case = write_case(tmp_path, {"sil": 0.5, "PP": 1.0}, {"sil": RED, "PP": RED})
    out = run_teeth(tmp_path, case, visemes)
    assert json.loads((out / "teeth.json").read_text())["pooled_from"] == []
    assert not (read_png(out / "teeth_known.png") > 0).any()
