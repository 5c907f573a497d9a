"""colour stage: its run end to end, a photo without a chart, bad corners."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline import InputError, StageContext
from stages import colour as colour_stage
from tests.visemesh.texture.charts import CAST, CHART, chart_photo, write_image
from visemesh.texture import images
from visemesh.texture.chart import reference_rgb, sample_patches
from visemesh.texture.correction import delta_e2000


def _run(tmp_path, photo, corners=(), neutral=None, item="aa"):
    out = tmp_path / "out"
    ctx = StageContext.for_test(
        colour_stage.STAGE,
        out,
        inputs={"photo": photo, "neutral": neutral},
        item=item,
        settings={
            "camera.encoding": "srgb_display",
            "camera.chart": CHART,
            "camera.chart_corners_px": corners,
        },
    )
    colour_stage.STAGE.run(ctx, colour_stage.Params())
    return out


def test_a_photo_without_a_chart_takes_the_neutral_photos_correction(tmp_path):
    img, _ = chart_photo(width=640, height=480)
    write_image(tmp_path / "sil.tif", img)
    neutral = _run(tmp_path / "sil", tmp_path / "sil.tif", item="sil")
    # the same light, no chart: a backdrop and three of the chart's colours, cast alike
    ref = reference_rgb(CHART)
    bare = np.full((480, 640, 3), 0.18, np.float32)
    for k, (y, x) in zip((1, 13, 15), ((60, 60), (200, 300), (330, 450))):
        bare[y : y + 60, x : x + 60] = ref[k]
    write_image(tmp_path / "aa.tif", np.clip(bare @ CAST.T, 0, 1).astype(np.float32))
    out = _run(tmp_path / "aa", tmp_path / "aa.tif", neutral=neutral / "colour.json")
    rep = json.loads((out / "colour.json").read_text())
    own = json.loads((neutral / "colour.json").read_text())
    assert rep["correction_from"].startswith("sil.tif (the neutral's photo")
    assert rep["chart_found_by"] is None and rep["matrix"] == own["matrix"]
    lin = images.read_exr(out / "photo_linear.exr")
    for k, (y, x) in zip((1, 13, 15), ((60, 60), (200, 300), (330, 450))):
        got = np.median(lin[y + 10 : y + 50, x + 10 : x + 50].reshape(-1, 3), axis=0)
        assert delta_e2000(got[None], ref[k][None])[0] < 2.0, k  # the cast is gone
    # the neutral's own photo must show the chart
    with pytest.raises(InputError, match="no 24-patch colour chart found.*neutral viseme's photo"):
        _run(tmp_path / "n2", tmp_path / "aa.tif", item="sil")


def test_run_writes_exr_and_report_deterministically(tmp_path):
    img, corners = chart_photo()
    write_image(tmp_path / "aa.tif", img)
    a = _run(tmp_path / "a", tmp_path / "aa.tif", corners.tolist())
    b = _run(tmp_path / "b", tmp_path / "aa.tif", corners.tolist())
    for name in ("photo_linear.exr", "colour.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    rep = json.loads((a / "colour.json").read_text())
    assert rep["method"] == "Finlayson 2015" and rep["chart_found_by"] == "session chart_corners_px"
    assert rep["de2000_after"]["mean"] < 1.5 < 8 < rep["de2000_before"]["mean"]
    lin = images.read_exr(a / "photo_linear.exr")
    ref = reference_rgb(CHART)
    assert np.abs(sample_patches(lin, corners) - ref).max() < 0.03


def test_bad_corners_are_an_input_error(tmp_path):
    img, _ = chart_photo()
    write_image(tmp_path / "aa.tif", img)
    with pytest.raises(InputError, match="4 \\[x, y\\] pairs expected"):
        _run(tmp_path, tmp_path / "aa.tif", [[1, 2], [3, 4]])
