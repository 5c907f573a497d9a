"""The studio camera's model: camera.json's calibration (OpenCV intrinsics, Brown-Conrady
distortion, pose in the scanner frame) and the projection of scanner-frame points into its
photo's pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline import InputError
from visemesh.formats import Points

CALIBRATION_FIELDS = (
    "width",
    "height",
    "fx",
    "fy",
    "cx",
    "cy",
    "k1",
    "k2",
    "p1",
    "p2",
    "k3",
    "rotation",
    "translation",
)


@dataclass(frozen=True)
class Camera:
    """camera.json, OpenCV convention: x_cam = R @ X + t; x right, y down, z forward."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float
    k2: float
    p1: float
    p2: float
    k3: float
    rotation: tuple
    translation: tuple

    @property
    def R(self) -> np.ndarray:
        return np.asarray(self.rotation, np.float64)

    @property
    def t(self) -> np.ndarray:
        return np.asarray(self.translation, np.float64)

    @property
    def centre(self) -> np.ndarray:
        """Where the camera is, scanner frame, metres."""
        return -self.R.T @ self.t


def parse_camera(data: dict, name: str = "camera.json") -> Camera:
    """Validate camera.json data; InputError names the missing or bad field."""
    if not isinstance(data, dict):
        raise InputError(f"{name}: a JSON object expected, got {type(data).__name__}")
    missing = [f for f in CALIBRATION_FIELDS if f not in data]
    if missing:
        raise InputError(
            f"{name}: missing calibration fields {missing}; the file needs "
            f"{list(CALIBRATION_FIELDS)} (OpenCV intrinsics, distortion and pose)"
        )
    try:
        values = {f: float(data[f]) for f in CALIBRATION_FIELDS[2:11]}
        width, height = int(data["width"]), int(data["height"])
        rot = np.asarray(data["rotation"], np.float64)
        trans = np.asarray(data["translation"], np.float64)
    except (TypeError, ValueError):
        raise InputError(
            f"{name}: calibration fields must be numbers (rotation 3x3, translation 3)"
        ) from None
    if rot.shape != (3, 3) or trans.shape != (3,):
        raise InputError(
            f"{name}: rotation must be 3x3 and translation 3 numbers, got "
            f"{list(rot.shape)} and {list(trans.shape)}"
        )
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-4) or np.linalg.det(rot) < 0:
        raise InputError(
            f"{name}: rotation is not a rotation matrix (R R^T != I or det < 0); "
            f"re-export the calibration"
        )
    if width <= 0 or height <= 0 or values["fx"] <= 0 or values["fy"] <= 0:
        raise InputError(f"{name}: width, height, fx and fy must be positive")
    return Camera(
        width=width,
        height=height,
        rotation=tuple(map(tuple, rot.tolist())),
        translation=tuple(trans.tolist()),
        **values,
    )


def project(points: Points, cam: Camera, dtype: type = np.float64) -> tuple[np.ndarray, np.ndarray]:
    """Project scanner-frame points into the photo.

    points : (n, 3) float, metres.  dtype : working precision (float32 is enough for texels:
    2e-4 px at 4096 px, and twice as fast).
    Returns pixels (n, 2) (x = column, y = row, (0, 0) the centre of the top-left pixel) and
    depth (n,), metres along the optical axis (<= 0: behind the camera), both ``dtype``.
    """
    p = np.asarray(points, dtype)
    u, v, z = project_xyz(p[:, 0], p[:, 1], p[:, 2], cam)
    return np.stack([u, v], axis=1), z


def project_xyz(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, cam: Camera
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`project` on coordinate columns (n,) each, in their dtype: returns columns u, v, depth.

    Columns rather than (n, 3) rows because every step is then a contiguous 1-D operation.
    """
    dt = x.dtype.type
    r, t = cam.R, cam.t
    xc = x * dt(r[0, 0]) + y * dt(r[0, 1]) + z * dt(r[0, 2]) + dt(t[0])
    yc = x * dt(r[1, 0]) + y * dt(r[1, 1]) + z * dt(r[1, 2]) + dt(t[1])
    zc = x * dt(r[2, 0]) + y * dt(r[2, 1]) + z * dt(r[2, 2]) + dt(t[2])
    inv = 1 / np.maximum(zc, dt(1e-9))
    xc *= inv
    yc *= inv
    xx, yy, xy = xc * xc, yc * yc, xc * yc
    r2 = xx + yy
    radial = 1 + r2 * (dt(cam.k1) + r2 * (dt(cam.k2) + r2 * dt(cam.k3)))
    u = (xc * radial + dt(2 * cam.p1) * xy + dt(cam.p2) * (r2 + 2 * xx)) * dt(cam.fx) + dt(cam.cx)
    v = (yc * radial + dt(cam.p1) * (r2 + 2 * yy) + dt(2 * cam.p2) * xy) * dt(cam.fy) + dt(cam.cy)
    return u, v, zc
