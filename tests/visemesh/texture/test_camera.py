"""The camera model: projection as OpenCV's, calibration checks."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import InputError
from tests.visemesh.texture.helpers import good_calibration, look_camera
from visemesh.texture.camera import parse_camera, project


def test_project_matches_opencv():
    cv2 = pytest.importorskip("cv2")
    cam = look_camera()
    pts = np.random.default_rng(0).uniform([-0.1, -0.1, -0.6], [0.1, 0.1, -0.4], (50, 3))
    ours, z = project(pts, cam)
    rvec, _ = cv2.Rodrigues(cam.R)
    dist = np.array([cam.k1, cam.k2, cam.p1, cam.p2, cam.k3])
    k = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]])
    theirs, _ = cv2.projectPoints(pts, rvec, cam.t, k, dist)
    assert np.allclose(ours, theirs.reshape(-1, 2), atol=1e-6)
    assert (z > 0).all()
    ours32, _ = project(pts, cam, np.float32)
    assert ours32.dtype == np.float32 and np.allclose(ours32, ours, atol=2e-3)


def test_missing_calibration_fields_are_named():
    data = good_calibration()
    del data["k1"], data["translation"]
    with pytest.raises(
        InputError,
        match=r"camera.json: missing calibration fields \['k1', "
        r"'translation'\]",
    ):
        parse_camera(data)


def test_bad_rotation_is_rejected():
    data = good_calibration()
    data["rotation"] = [[2, 0, 0], [0, 1, 0], [0, 0, 1]]
    with pytest.raises(InputError, match="not a rotation matrix"):
        parse_camera(data)
