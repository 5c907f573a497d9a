"""export: glTF 2.0 binary with morph targets per viseme, the weights animation and the texture."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from pipeline import InputError, StageContext
from stages import export
from tests import synthetic_face as sf
from tests.paths import ROOT
from visemesh.rendering.gltf import read_glb

VISEMES = ("sil", "PP", "aa")


def validator_dir() -> Path | None:
    """The npm package gltf-validator: $VISEMESH_GLTF_VALIDATOR, or .venv/node/node_modules."""
    given = os.environ.get("VISEMESH_GLTF_VALIDATOR")
    path = Path(given) if given else ROOT / ".venv" / "node" / "node_modules" / "gltf-validator"
    return path if (path / "package.json").exists() else None


def validate(glb: Path) -> dict:
    node, pkg = shutil.which("node"), validator_dir()
    if node is None or pkg is None:
        pytest.skip(
            "the Khronos glTF validator needs node and the npm package gltf-validator: "
            "npm install --prefix .venv/node gltf-validator@2.0.0-dev.3.10"
        )
    script = (
        "const v=require(process.argv[1]);const fs=require('fs');"
        "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[2])),{maxIssues:50})"
        ".then(r=>{console.log(JSON.stringify(r.issues));})"
        ".catch(e=>{console.error(String(e));process.exit(3);});"
    )
    out = subprocess.run(
        [node, "-e", script, str(pkg), str(glb)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    return json.loads(out.stdout)


def inputs_for(tmp_path: Path, n_frames: int = 12) -> dict:
    data = sf.face(n_visemes=3, grid=8, texture_px=16)
    inputs = sf.write_inputs(data, tmp_path / "in", VISEMES, sf.sine_weights(n_frames, 3))
    png = tmp_path / "in" / "texture.png"
    import OpenImageIO as oiio

    out = oiio.ImageOutput.create(str(png))
    out.open(str(png), oiio.ImageSpec(16, 16, 3, oiio.UINT8))
    out.write_image(np.full((16, 16, 3), 128, np.uint8))
    out.close()
    return {
        "fitted": inputs["fitted"],
        "neutral": inputs["fitted"]["sil"],
        "atlas": inputs["atlas"],
        "texture": png,
        "weights": inputs["weights"],
    }, data


def run_stage(tmp_path: Path, inputs: dict, name: str) -> Path:
    ctx = StageContext.for_test(
        export.STAGE,
        tmp_path / name,
        inputs=inputs,
        settings={"render.fps": 30},
        items={"visemes": VISEMES},
    )
    export.run(ctx, export.Params())
    return tmp_path / name / "animation.glb"


def test_glb_has_morph_targets_animation_and_texture(tmp_path):
    inputs, data = inputs_for(tmp_path)
    glb = run_stage(tmp_path, inputs, "a")
    assert glb.read_bytes() == run_stage(tmp_path, inputs, "b").read_bytes()
    gltf, blob = read_glb(glb.read_bytes())
    mesh = gltf["meshes"][0]
    assert mesh["extras"]["targetNames"] == list(VISEMES)
    prim = mesh["primitives"][0]
    assert len(prim["targets"]) == 3
    anim = gltf["animations"][0]
    times = gltf["accessors"][anim["samplers"][0]["input"]]
    assert times["count"] == 12 and times["max"][0] == pytest.approx(11 / 30)
    assert gltf["images"][0]["mimeType"] == "image/png"

    def array(index, dtype, width):
        acc = gltf["accessors"][index]
        view = gltf["bufferViews"][acc["bufferView"]]
        raw = blob[view["byteOffset"] : view["byteOffset"] + view["byteLength"]]
        return (
            np.frombuffer(raw, dtype).reshape(acc["count"], width)
            if width > 1
            else np.frombuffer(raw, dtype)
        )

    # base + sum w_v target_v reproduces render's blend sum w_v fitted_v (all vertices).
    base = array(prim["attributes"]["POSITION"], "<f4", 3)
    w = np.array([0.2, 0.3, 0.5])
    morphed = base + sum(wi * array(t["POSITION"], "<f4", 3) for wi, t in zip(w, prim["targets"]))
    expect = np.tensordot(w, data["vertices"], 1)[data["vertex_of_uv"]]
    np.testing.assert_allclose(morphed, expect, atol=1e-6)  # scanner frame in the mesh
    centre = (expect.min(0) + expect.max(0)) / 2
    np.testing.assert_allclose(
        gltf["nodes"][0]["translation"], -centre, atol=0.02
    )  # node: to origin
    uv = array(prim["attributes"]["TEXCOORD_0"], "<f4", 2)
    np.testing.assert_allclose(uv[:, 1], 1 - data["uv"][:, 1], atol=1e-7)  # top-left origin


def test_khronos_validator_reports_no_errors(tmp_path):
    inputs, _ = inputs_for(tmp_path)
    issues = validate(run_stage(tmp_path, inputs, "v"))
    assert issues["numErrors"] == 0, issues["messages"]
    assert issues["numWarnings"] == 0, issues["messages"]


def test_mismatched_weights_are_rejected(tmp_path):
    inputs, _ = inputs_for(tmp_path)
    np.save(inputs["weights"], np.full((4, 2), 0.5, np.float32))
    with pytest.raises(InputError, match=r"do not match the 3 fitted visemes"):
        run_stage(tmp_path, inputs, "bad")
