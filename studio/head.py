"""The subject's head at rest: its proportions and the parametric skin surface.

The skin is one parametric surface: a superellipsoid head (`HeadShape`, `SHAPE`) with face
features added as smooth bumps (nose, brows, eye sockets, cheekbones, lips, chin). Grid
parameters (s in [-1, 1] around, t in [0, 1] up) map to azimuth and latitude (`angles`), and
those to rest positions in the head's local frame (`rest_skin`: head centre at 0, +y up, face
toward +z; metres). `smoothstep` and `gauss` are the smooth profiles the head, the mouth shapes
(studio/mouth.py) and the albedo (studio/albedo.py) are built from.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HeadShape:
    """This subject's proportions, metres (local frame: head centre at 0, face toward +z)."""

    half_width: float = 0.074
    half_depth: float = 0.096
    top: float = 0.122  # crown above the centre
    bottom: float = 0.112  # underside of the chin below the centre
    squareness: float = 2.6  # superellipse exponent of the horizontal section
    mouth_y: float = -0.060
    mouth_half_width: float = 0.024
    eye_y: float = 0.012
    eye_x: float = 0.033
    nose_tip: float = 0.024  # protrusion of the nose tip
    chin_y: float = -0.093
    hairline_y: float = 0.070


SHAPE = HeadShape()
VERMILION_UPPER_M = 0.0095  # the lips' red reaches this far above the mouth line at its middle
VERMILION_LOWER_M = 0.0115  # ... and this far below it


def vermilion_border(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How far above and below the mouth line the lips' red ends at rest x (metres, each (n,)):
    an ellipse through the mouth's corners, the slit's ends. The albedo colours the lips inside
    it and the outer lip landmarks sit on it, as iBUG's sit on the vermilion border."""
    prof = np.sqrt(np.clip(1 - (np.asarray(x, np.float64) / SHAPE.mouth_half_width) ** 2, 0, 1))
    return VERMILION_UPPER_M * prof, VERMILION_LOWER_M * prof


def smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def gauss(x: np.ndarray, y: np.ndarray, cx: float, cy: float, sx: float, sy: float) -> np.ndarray:
    return np.exp(-0.5 * (((x - cx) / sx) ** 2 + ((y - cy) / sy) ** 2))


def angles(s: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grid parameters (s in [-1, 1] around, t in [0, 1] up) -> azimuth and latitude, radians.

    Cubic maps put most samples on the face: about 3x the density at the front and at the
    mouth line, where the lips need millimetre resolution.
    """
    phi = np.pi * (0.32 * s + 0.68 * s**3)
    lat_mouth = np.arcsin(SHAPE.mouth_y / SHAPE.bottom)
    tp = 2 * t - 1
    reach = np.where(tp >= 0, 1.50 - lat_mouth, lat_mouth + 1.45)
    lat = lat_mouth + reach * (0.4 * tp + 0.6 * tp**3)
    return phi, lat


def rest_skin(phi: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """Rest position of skin points, local frame (head centre at 0), (..., 3) metres."""
    sh = SHAPE
    e = 2.0 / sh.squareness
    c, s = np.cos(phi), np.sin(phi)
    cl = np.cos(lat)
    # Superellipse horizontally; the lower face narrows toward the chin.
    narrow = 1.0 - 0.22 * smoothstep(-0.1, -1.1, lat)
    x = sh.half_width * narrow * np.sign(s) * np.abs(s) ** e * cl
    z = sh.half_depth * np.sign(c) * np.abs(c) ** e * cl
    # Crown and chin radii differ; blend them smoothly so the surface has no crease at lat 0.
    y = (sh.bottom + (sh.top - sh.bottom) * smoothstep(-0.5, 0.5, lat)) * np.sin(lat)
    front = smoothstep(0.15, 0.55, c) * smoothstep(-1.35, -1.1, lat)
    z = z + front * _features(x, y)
    return np.stack([x, y, z], axis=-1)


def _features(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Forward offsets (metres) of the face features at front coordinates (x, y)."""
    sh = SHAPE
    nose_profile = np.interp(
        y,
        [-0.048, -0.041, -0.030, -0.005, 0.018, 0.030],
        [0.0, 0.010, sh.nose_tip, 0.013, 0.006, 0.0],
    )
    nose_width = np.interp(y, [-0.045, -0.030, 0.0, 0.03], [0.011, 0.010, 0.007, 0.007])
    dz = nose_profile * np.exp(-0.5 * (x / nose_width) ** 2)
    for sx in (-1, 1):
        dz += 0.005 * gauss(x, y, sx * 0.015, -0.037, 0.006, 0.005)  # nose wings
        dz -= 0.009 * gauss(x, y, sx * sh.eye_x, sh.eye_y, 0.014, 0.010)  # eye sockets
        dz += 0.005 * gauss(x, y, sx * sh.eye_x, sh.eye_y, 0.008, 0.006)  # eyeballs
        dz += 0.004 * gauss(x, y, sx * 0.030, 0.032, 0.018, 0.006)  # brow ridges
        dz += 0.006 * gauss(x, y, sx * 0.046, -0.012, 0.014, 0.014)  # cheekbones
    m = sh.mouth_y
    dz += 0.0065 * gauss(x, y, 0.0, m + 0.005, 0.020, 0.0045)  # upper lip
    dz += 0.0060 * gauss(x, y, 0.0, m - 0.007, 0.017, 0.0050)  # lower lip
    dz -= 0.0030 * gauss(x, y, 0.0, m - 0.018, 0.020, 0.004)  # labiomental fold
    dz += 0.0090 * gauss(x, y, 0.0, sh.chin_y, 0.016, 0.011)  # chin
    return dz
