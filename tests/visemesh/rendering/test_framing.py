"""rendering.camera: the framing camera and its OpenGL matrix."""

from __future__ import annotations

import numpy as np
import pytest

from tests import synthetic_face as sf
from visemesh.rendering.framing import camera_mvp, framing_camera


def test_camera_mvp_matches_the_opencv_projection():
    cam = {
        "width": 640,
        "height": 480,
        "fx": 500.0,
        "fy": 510.0,
        "cx": 320.5,
        "cy": 239.0,
        "rotation": np.eye(3).tolist(),
        "translation": [0.01, -0.02, 0.0],
    }
    X = np.array([0.03, 0.05, 0.6])  # in front of an OpenCV camera (z forward)
    xc = X + cam["translation"]
    u, v = cam["fx"] * xc[0] / xc[2] + cam["cx"], cam["fy"] * xc[1] / xc[2] + cam["cy"]
    clip = camera_mvp(cam, 0.1, 2.0) @ np.append(X, 1.0)
    ndc = clip[:3] / clip[3]
    col = (ndc[0] + 1) / 2 * cam["width"] - 0.5  # pixel centre convention
    row = cam["height"] - (ndc[1] + 1) / 2 * cam["height"] - 0.5
    assert col == pytest.approx(u) and row == pytest.approx(v)
    assert -1 < ndc[2] < 1


def test_framing_camera_centres_the_skin():
    data = sf.face(n_visemes=1, grid=8)
    cam = framing_camera(data["vertices"][0].astype(np.float64), data["part"], (100, 50), 20.0, 1.2)
    assert cam["width"] == 100 and cam["height"] == 50
    centre = data["vertices"][0][data["part"] == 0].mean(0)
    xc = np.asarray(cam["rotation"]) @ centre + cam["translation"]
    assert xc[2] > 0  # in front of the camera
    assert cam["fx"] * xc[0] / xc[2] + cam["cx"] == pytest.approx(49.5, abs=2)


def test_a_head_in_a_depth_cameras_frame_is_filmed_from_in_front_upright():
    """+y down and the face toward -z (a depth camera's frame): the camera on the scanner
    convention's +z side saw the back of the head upside down. It now films the head in its
    own frame: the same picture as the head in the convention's frame."""
    from visemesh.geometry.head_frame import head_frame
    from visemesh.registration.generic_face import generic_face
    from visemesh.texture.camera import parse_camera, project

    t = generic_face()
    v, lm, part = t["vertices"].astype(np.float64), t["landmarks"], t["part"]
    assert head_frame(v, lm) is None  # the convention: as it always was
    flip = np.diag([1.0, -1.0, -1.0])
    turned = v @ flip.T
    axes = head_frame(turned, lm)
    assert axes is not None and axes[1] @ [0, -1, 0] > 0.9 and axes[2] @ [0, 0, -1] > 0.9
    pixels = []
    for verts, frame in ((turned, axes), (v, axes @ flip)):
        cam = parse_camera(framing_camera(verts, part, (200, 200), 20.0, 1.2, frame))
        uv, depth = project(verts[lm[[8, 30, 36, 45]]], cam)
        assert (depth > 0).all()
        pixels.append(uv)
    np.testing.assert_allclose(pixels[0], pixels[1], atol=1e-6)
    chin, nose, right_eye, left_eye = pixels[0]
    assert right_eye[1] < chin[1] and right_eye[0] < nose[0] < left_eye[0]  # upright, facing
