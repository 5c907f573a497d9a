"""The framing camera: a pinhole in front of the face, and its OpenGL matrices.

Cameras are dicts in camera.json's convention (OpenCV intrinsics, x_cam = R @ X + t, metres).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from visemesh.formats import Points


def framing_camera(
    vertices: Points,
    part: np.ndarray | None,
    size: tuple[int, int],
    fov_y_deg: float,
    margin: float,
    axes: np.ndarray | None = None,
) -> dict[str, Any]:
    """A pinhole camera on the scanner's side (+z) looking down -z at the face's skin.

    vertices : (n, 3) metres, the neutral mesh.  part : (n,) uint8 codes (0 = skin) or None.
    size : (width, height) pixels.  axes : (3, 3) rows the head's right, up and forward
    (`head_frame`) for a scan whose frame is not the scanner's convention: the camera is then
    in front of the face along its forward, upright along its up.  Returns a camera dict in
    camera.json's convention (OpenCV intrinsics, x_cam = R @ X + t), without distortion.
    """
    width, height = size
    skin = vertices if part is None or not np.any(part == 0) else vertices[part == 0]
    if axes is not None:
        skin = skin @ np.asarray(axes, np.float64).T  # in the head's frame
    lo, hi = skin.min(axis=0), skin.max(axis=0)
    centre = (lo + hi) / 2
    f = (height / 2) / math.tan(math.radians(fov_y_deg) / 2)
    # Distance at which the face's height (or width, for a narrow frame) fills the frame / margin.
    half = max((hi[1] - lo[1]) / 2, (hi[0] - lo[0]) / 2 * height / width) * margin
    distance = half * f / (height / 2) + (hi[2] - centre[2])
    eye = np.array([centre[0], centre[1], hi[2] + distance - (hi[2] - centre[2])])
    rotation = np.diag([1.0, -1.0, -1.0])  # camera x = X, y down = -Y, forward = -Z
    if axes is not None:
        eye = np.asarray(axes, np.float64).T @ eye
        rotation = rotation @ np.asarray(axes, np.float64)
    translation = -rotation @ eye
    return {
        "width": int(width),
        "height": int(height),
        "fx": f,
        "fy": f,
        "cx": (width - 1) / 2,
        "cy": (height - 1) / 2,
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "k3": 0.0,
        "rotation": rotation.tolist(),
        "translation": translation.tolist(),
    }


def camera_mvp(camera: dict[str, Any], near_m: float, far_m: float) -> np.ndarray:
    """The OpenGL clip-from-scanner matrix of an OpenCV camera (camera.json convention).

    Pixel (0, 0) is the centre of the top-left pixel; the rendered image, read top row first,
    lines up with the camera's pixels.  Distortion (k1..k3, p1, p2) is not modelled.
    Returns (4, 4) float64, column vectors (clip = M @ [X, 1]).
    """
    projection, view = camera_matrices(camera, near_m, far_m)
    return projection @ view


def camera_matrices(
    camera: dict[str, Any], near_m: float, far_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """`camera_mvp`'s two factors, (projection, view), each (4, 4) float64: for a viewer
    that takes them apart (three.js's camera)."""
    w, h = camera["width"], camera["height"]
    fx, fy, cx, cy = camera["fx"], camera["fy"], camera["cx"], camera["cy"]
    view = np.eye(4)
    # OpenCV camera (y down, z forward) -> GL eye (y up, z backward).
    view[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ np.asarray(camera["rotation"], dtype=np.float64)
    view[:3, 3] = np.diag([1.0, -1.0, -1.0]) @ np.asarray(camera["translation"], dtype=np.float64)
    n, f = near_m, far_m
    proj = np.array(
        [
            [2 * fx / w, 0.0, 1 - 2 * (cx + 0.5) / w, 0.0],
            [0.0, 2 * fy / h, 2 * (cy + 0.5) / h - 1, 0.0],
            [0.0, 0.0, -(f + n) / (f - n), -2 * f * n / (f - n)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )
    return proj, view


def depth_range(vertices: np.ndarray, camera: dict[str, Any]) -> tuple[float, float]:
    """Near and far planes (metres) that bracket every viseme's mesh in front of the camera.

    vertices : (n_visemes, n, 3) or (n, 3).
    """
    pts = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    z = pts @ np.asarray(camera["rotation"])[2] + camera["translation"][2]
    lo, hi = float(z.min()), float(z.max())
    pad = max(hi - lo, 1e-3)
    return max(lo - pad, 1e-3, hi * 1e-4), hi + pad
