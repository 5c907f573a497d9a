"""fit stage: its outputs through StageContext, and a bad input refused."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from pipeline import InputError, StageContext
from stages.fit import STAGE
from tests.geometry_data import FAST, synthetic_scan
from visemesh.formats import write_npz, write_ply
from visemesh.registration.generic_face import generic_face


@pytest.fixture(scope="module")
def template():
    return generic_face()


def write_inputs(folder, template, pts, nrm) -> dict:
    """The fit stage's inputs for one scan: no landmarks, the scanner at the origin."""
    write_ply(folder / "scan.ply", pts, normals=nrm)
    write_npz(folder / "template.npz", template)
    (folder / "lm.json").write_text(json.dumps({"scheme": "ibug68", "points": {}}))
    (folder / "scanner.json").write_text(json.dumps({"position_m": [0, 0, 0]}))
    return {
        "clean_scan": folder / "scan.ply",
        "template": folder / "template.npz",
        "landmarks": folder / "lm.json",
        "scanner": folder / "scanner.json",
        "neutral": None,
    }


def test_stage_outputs_and_errors(tmp_path, template):
    pts, nrm, truth = synthetic_scan(template)
    inputs = write_inputs(tmp_path, template, pts, nrm)
    ctx = StageContext.for_test(STAGE, tmp_path / "out", inputs=inputs, item="sil")
    STAGE.run(ctx, FAST)
    with np.load(tmp_path / "out" / "fitted.npz") as z:
        assert z["vertices"].dtype == np.float32
        assert np.array_equal(z["faces"], template["faces"])
    rep = json.loads((tmp_path / "out" / "fit.json").read_text())
    assert rep["landmark_source"].startswith("the scan's profile")  # none given
    # each landmark says where it came from: here the lips' from the profiles, the rest
    # from the template's proportions, unmeasured
    sources = {k: v["source"] for k, v in rep["landmarks"].items()}
    assert len(sources) == 68 and "given" not in sources.values()
    found = {k.removeprefix("ibug_") for k in rep["profile_landmarks"] if k.startswith("ibug_")}
    assert {k for k, s in sources.items() if s == "scan profile"} == found
    assert all(rep["landmarks"][k]["off_mm"] < 10 for k in found)
    assert rep["landmarks"]["36"] == {"source": "template", "off_mm": None}
    assert {"mean_mm", "p95_mm", "max_mm"} <= set(rep["errors"]["lips"])
    lmj = json.loads((tmp_path / "out" / "landmarks.json").read_text())
    assert lmj["scheme"] == "ibug68" and len(lmj["points"]) == 68
    assert (tmp_path / "out" / "fit_error.png").stat().st_size > 1000
    write_ply(tmp_path / "few.ply", pts[:100], normals=nrm[:100])
    ctx = StageContext.for_test(
        STAGE, tmp_path / "bad", inputs={**inputs, "clean_scan": tmp_path / "few.ply"}, item="aa"
    )
    with pytest.raises(InputError, match="100 points"):
        STAGE.run(ctx, FAST)


def test_lip_landmarks_from_the_photo_when_none_are_given(tmp_path, template):
    from studio import camera
    from studio.scanner import scan_points
    from visemesh.geometry.cloud import Params as CleanParams
    from visemesh.geometry.cloud import clean

    pts, nrm, _ = clean(scan_points("sil"), np.zeros(3), CleanParams())
    inputs = write_inputs(tmp_path, template, pts, nrm)
    (tmp_path / "camera.json").write_text(json.dumps(camera.calibration().to_json()))
    camera.write_photo(tmp_path / "sil.tif", camera.photo("sil"))  # as the studio's camera writes
    inputs.update(photo=tmp_path / "sil.tif", calibration=tmp_path / "camera.json")
    settings = {"camera.encoding": "srgb_display"}
    ctx = StageContext.for_test(
        STAGE, tmp_path / "out", inputs=inputs, item="sil", settings=settings
    )
    STAGE.run(ctx, FAST)
    rep = json.loads((tmp_path / "out" / "fit.json").read_text())
    assert rep["photo_lips"]["taken"] >= 16 and rep["photo_lips"]["why_none"] is None
    assert rep["landmark_source"].startswith("the viseme's photo")
    from_photo = [k for k, v in rep["landmarks"].items() if v["source"] == "photo"]
    assert len(from_photo) == rep["photo_lips"]["taken"]
    assert all(48 <= int(k) < 68 and rep["landmarks"][k]["off_mm"] < 4 for k in from_photo)
    # turned off, the photo is not looked at
    off = dataclasses.replace(FAST, photo_landmarks=False)
    ctx = StageContext.for_test(
        STAGE, tmp_path / "off", inputs=inputs, item="sil", settings=settings
    )
    STAGE.run(ctx, off)
    assert "photo_lips" not in json.loads((tmp_path / "off" / "fit.json").read_text())
