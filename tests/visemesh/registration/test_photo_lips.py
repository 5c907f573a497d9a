"""photo_lips: the lip landmarks found in the studio's photos, from a start millimetres off."""

from __future__ import annotations

import numpy as np
import pytest

from studio import camera, landmarks
from studio.scanner import scan_points
from visemesh.geometry.cloud import Params as CleanParams
from visemesh.geometry.cloud import clean
from visemesh.registration.photo_lips import find_photo_lips, photo_landmarks
from visemesh.texture.camera import parse_camera
from visemesh.texture.images import srgb_decode

CAM = parse_camera(camera.calibration().to_json())


def _case(viseme: str):
    scan, _, _ = clean(scan_points(viseme), np.zeros(3), CleanParams())
    photo = srgb_decode(camera.photo(viseme)).astype(np.float32)
    return photo, scan, landmarks.landmarks(viseme)[48:68]


def _start(true: np.ndarray) -> np.ndarray:
    """A first fit's lips as they go wrong: 2.5 mm low, 1 mm to one side, 8 % too narrow."""
    centre = true.mean(axis=0)
    start = centre + (true - centre) * np.array([0.92, 1.0, 1.0])
    return start + np.array([0.001, -0.0025, 0.0])


@pytest.mark.parametrize("viseme", ["sil", "ou", "E"])
def test_lips_found_near_the_truth(viseme):
    photo, scan, true = _case(viseme)
    start = _start(true)
    lips = find_photo_lips(photo, CAM, start, scan)
    assert lips.why == "" and len(lips.points) >= 18
    err = np.array([np.linalg.norm(p - true[i - 48]) for i, p in lips.points.items()]) * 1e3
    before = np.linalg.norm(start - true, axis=1).mean() * 1e3
    assert err.mean() < 1.6 < before, (err.mean(), before)
    upper = [np.linalg.norm(lips.points[i] - true[i - 48]) * 1e3 for i in range(49, 54)]
    assert max(upper) < 1.5, upper  # the upper lip's red border is sharp against the skin
    # a shut mouth's inner points lie where the lips meet; an open one's on the opening
    assert (set(lips.shut) == set(range(60, 68))) == (viseme == "sil")
    assert all(c >= 0 for c in lips.contrast.values())


def test_no_colour_no_landmarks():
    photo, scan, true = _case("sil")
    grey = np.repeat(photo.mean(axis=2, keepdims=True), 3, axis=2)
    lips = find_photo_lips(grey, CAM, _start(true), scan)
    assert lips.points == {} and "colour" in lips.why


def test_given_landmarks_win_and_far_moves_are_left():
    photo, scan, true = _case("sil")
    start = _start(true)
    given = {48: true[0], 54: true[6]}
    taken, lips = photo_landmarks(photo, CAM, start, scan, given, max_move_mm=6.0)
    assert lips is not None and not set(taken) & set(given) and len(taken) >= 16
    tight, _ = photo_landmarks(photo, CAM, start, scan, given, max_move_mm=0.5)
    assert len(tight) < len(taken)
    everything = {i: true[i - 48] for i in range(48, 68)}
    assert photo_landmarks(photo, CAM, start, scan, everything, 6.0) == ({}, None)
    assert photo_landmarks(None, CAM, start, scan, {}, 6.0) == ({}, None)
