"""bake stage: its run end to end, its outputs, its input errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline import InputError, StageContext
from stages import bake as bake_stage
from tests.visemesh.texture.helpers import good_calibration, look_camera, pattern, surface
from visemesh.texture import images
from visemesh.texture.bake import FROM_NEUTRAL, SEEN, bake_texture, render_view


def stage_inputs(tmp_path, photo_size=320):
    v, f, uv, part = surface()
    cam = look_camera()
    photo = render_view(v, f, uv, f, pattern(128), cam)
    if photo_size != 320:
        photo = np.zeros((photo_size, photo_size, 3), np.float32)
    images.write_exr(tmp_path / "photo_linear.exr", photo)
    np.savez(
        tmp_path / "fitted.npz",
        vertices=v.astype(np.float32),
        faces=f,
        part=part,
        landmarks=np.full(68, -1, np.int32),
    )
    np.savez(
        tmp_path / "atlas.npz", uv=uv, faces_uv=f, vertex_of_uv=np.arange(len(uv), dtype=np.int32)
    )
    (tmp_path / "camera.json").write_text(json.dumps(good_calibration()))
    return {
        "photo": tmp_path / "photo_linear.exr",
        "fitted": tmp_path / "fitted.npz",
        "atlas": tmp_path / "atlas.npz",
        "calibration": tmp_path / "camera.json",
        "neutral": None,
        "neutral_coverage": None,
    }


def run_stage(out, inputs, item="sil", size=128):
    ctx = StageContext.for_test(
        bake_stage.STAGE, out, inputs=inputs, item=item, settings={"render.texture_px": size}
    )
    bake_stage.STAGE.run(ctx, bake_stage.Params())
    return out


def test_run_writes_outputs_deterministically(tmp_path):
    inputs = stage_inputs(tmp_path)
    a = run_stage(tmp_path / "a", inputs)
    b = run_stage(tmp_path / "b", inputs)
    for name in ("texture.exr", "texture.png", "coverage.png", "bake.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    report = json.loads((a / "bake.json").read_text())
    assert 0.3 < report["seen_fraction"] < 1
    assert report["inpainted_fraction"] > 0  # the hidden part, for the neutral viseme
    assert set(report["seen_fraction_by_part"]) == {"skin", "cavity"}
    tex = images.read_exr(a / "texture.exr")
    assert tex.shape == (128, 128, 3)
    # A second viseme with the same photo: what neither photo saw is inpainted again, not
    # copied from the neutral's own guesses; what it takes from the neutral (skin seen near
    # an occlusion edge) the neutral's photo saw.
    c = run_stage(
        tmp_path / "c",
        dict(inputs, neutral=a / "texture.exr", neutral_coverage=a / "coverage.png"),
        item="aa",
    )
    rep_c = json.loads((c / "bake.json").read_text())
    assert rep_c["inpainted_fraction"] == report["inpainted_fraction"]
    cov_a, cov_c = (bake_stage.read_coverage(d / "coverage.png", 128) for d in (a, c))
    taken = cov_c == FROM_NEUTRAL
    assert taken.any() and np.all(cov_a[taken] == SEEN)


def test_coverage_png_matches_the_bake(tmp_path):
    """coverage.png holds the same codes, texel for texel, as bake_texture returns (row 0 =
    top, like the texture); a 2-D array handed to OpenImageIO used to come out scrambled."""
    import OpenImageIO as oiio

    inputs = stage_inputs(tmp_path)
    out = run_stage(tmp_path / "a", inputs)
    v, f, uv, part = surface()
    photo = images.read_exr(inputs["photo"])
    _, coverage = bake_texture(photo, v, f, uv, f, look_camera(), 128, part=part)
    read = oiio.ImageBuf(str(out / "coverage.png")).get_pixels(oiio.UINT8)
    assert read.shape == (128, 128, 1)
    assert np.array_equal(read[..., 0], coverage)
    assert not np.array_equal(coverage, coverage.T)  # the check can tell a transpose


def test_photo_size_must_match_calibration(tmp_path):
    inputs = stage_inputs(tmp_path, photo_size=200)
    with pytest.raises(InputError, match="200x200 px, but camera.json says 320x320"):
        run_stage(tmp_path / "out", inputs)


def test_missing_calibration_file_is_an_input_error(tmp_path):
    inputs = stage_inputs(tmp_path)
    with pytest.raises(InputError, match="calibration is not set"):
        run_stage(tmp_path / "out", dict(inputs, calibration=None))
