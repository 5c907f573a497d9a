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
from visemesh.texture.atlas import rasterise_atlas, texel_parts
from visemesh.texture.images import read_png, srgb_encode, write_png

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
    pngs = {}
    for i, v in enumerate(VISEMES):
        pngs[v] = tmp_path / "in" / f"texture_{v}.png"
        write_png(pngs[v], np.full((16, 16, 3), 100 + 40 * i, np.uint8))
    return {
        "fitted": inputs["fitted"],
        "neutral": inputs["fitted"]["sil"],
        "atlas": inputs["atlas"],
        "textures": inputs["textures"],
        "texture_pngs": pngs,
        "weights": inputs["weights"],
    }, data


def run_stage(tmp_path: Path, inputs: dict, name: str) -> Path:
    ctx = StageContext.for_test(
        export.STAGE,
        tmp_path / name,
        inputs=inputs,
        settings={"render.fps": 30, "render.texture_px": 16},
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
    # every viseme's own texture is there, in the targets' order, for a viewer that blends them
    material = gltf["materials"][0]
    assert [
        gltf["images"][gltf["textures"][t]["source"]]["name"]
        for t in material["extras"]["visemeTextures"]
    ] == list(VISEMES)
    for i, t in enumerate(material["extras"]["visemeTextures"]):
        view = gltf["bufferViews"][gltf["images"][gltf["textures"][t]["source"]]["bufferView"]]
        data_png = blob[view["byteOffset"] : view["byteOffset"] + view["byteLength"]]
        assert data_png == inputs["texture_pngs"][VISEMES[i]].read_bytes()
    assert material["pbrMetallicRoughness"]["baseColorTexture"] == {"index": 0}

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


def test_the_viewers_texture_has_the_open_mouths_interior(tmp_path):
    inputs, data = inputs_for(tmp_path)
    # the lower lip's lowest and the upper's: open on every viseme but the first, the neutral
    # 66 on the lower lip's vertex that moves most, 62 on the skin vertex nearest it, which
    # the neutral's lip touches: the neutral's mouth shut, the others' open as far as it moved
    moved = np.linalg.norm(data["vertices"] - data["vertices"][0], axis=-1)
    b = int(np.argmax(moved.max(axis=0)))
    still = np.flatnonzero((data["part"] == 0) & (moved.max(axis=0) < 1e-6))
    a = int(
        still[
            np.argmin(np.linalg.norm(data["vertices"][0][still] - data["vertices"][0][b], axis=1))
        ]
    )
    landmarks = np.full(68, -1, np.int32)
    landmarks[62], landmarks[66] = a, b
    opened = [i for i in range(3) if moved[i, b] >= 0.002]  # as mouth_opening_m judges
    assert 0 < len(opened) < 3
    for i, v in enumerate(VISEMES):
        z = dict(np.load(inputs["fitted"][v]))
        z["landmarks"] = landmarks
        z["vertices"][b] = z["vertices"][a] + (data["vertices"][i][b] - data["vertices"][0][b])
        np.savez(inputs["fitted"][v], **z)
    glb = run_stage(tmp_path, inputs, "open")
    shown = read_png(glb.parent / "glb_texture.png")
    raster = rasterise_atlas(data["uv"], data["faces_uv"], 16)
    parts = texel_parts(raster, data["faces"], data["part"])
    cavity, skin = raster.texel[parts == 4], raster.texel[parts == 0]
    expect = np.median(data["textures"][opened].reshape(len(opened), -1, 3)[:, cavity], axis=0)
    got = shown.reshape(-1, 3)[cavity].astype(float) / 255
    assert len(cavity) and np.abs(got - srgb_encode(expect)).max() < 0.01
    neutral = srgb_encode(data["textures"][0].reshape(-1, 3)[skin])
    assert np.abs(shown.reshape(-1, 3)[skin] / 255 - neutral).max() < 0.01  # the neutral's skin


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
