"""cleanup stage: deterministic, reports what it wrote; the library's tests are in
tests/visemesh/geometry/test_cloud.py."""

from __future__ import annotations

import json

import pytest

from pipeline import StageContext
from stages.cleanup import STAGE, Params
from tests.visemesh.geometry import clouds
from visemesh.formats import read_ply, write_ply


@pytest.fixture(scope="module")
def sphere_cap():
    return clouds.sphere_cap()


def test_stage_deterministic_and_reports(tmp_path, sphere_cap):
    pts, _ = sphere_cap
    write_ply(tmp_path / "raw.ply", pts)
    (tmp_path / "scanner.json").write_text(json.dumps({"position_m": [0, 0, 0]}))
    blobs = []
    for d in ("a", "b"):
        ctx = StageContext.for_test(
            STAGE,
            tmp_path / d,
            inputs={"raw_scan": tmp_path / "raw.ply", "scanner": tmp_path / "scanner.json"},
        )
        STAGE.run(ctx, Params())
        blobs.append((tmp_path / d / "clean_scan.ply").read_bytes())
    assert blobs[0] == blobs[1]
    written = read_ply(tmp_path / "a" / "clean_scan.ply")
    assert written.normals is not None
    rep = json.loads((tmp_path / "a" / "cleanup.json").read_text())
    assert rep["points_in"] == len(pts) and rep["kept"] == len(written.points)  # as written
