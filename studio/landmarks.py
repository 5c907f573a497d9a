"""The subject's iBUG-68 landmarks: which ground-truth vertex carries each, and their JSON.

Each point is placed on the rest face (front coordinates, the subject's right at -x as in the
iBUG images) and snapped to a skin vertex, the inner-lip points to the upper or lower edge of
the lip slit; as the mesh's topology is the same for every viseme, so are the vertices
(`landmark_vertices`). `landmarks_json` writes the landmarks contract, optionally noisy as if
picked by hand.
"""

from __future__ import annotations

import zlib
from functools import lru_cache

import numpy as np

from studio.head import SHAPE, vermilion_border
from studio.subject import mesh, topology
from visemesh.registration.generic_face import SKIN


def _landmark_targets() -> list[tuple[float, float, str]]:
    """iBUG-68 points as rest front coordinates (x, y) and which vertices may carry them.

    The subject's right is -x (the scanner's left), as in the iBUG images.
    """
    sh = SHAPE
    # 0-16 jaw line, from the right ear (-x) round the chin to the left.
    pts = [
        (-0.066 * np.cos(np.pi * k / 16.0), -0.004 - 0.092 * np.sin(np.pi * k / 16.0), "front")
        for k in range(17)
    ]
    for side in (-1, 1):  # 17-21 right brow, 22-26 left brow
        xs = np.linspace(0.050, 0.014, 5) if side < 0 else np.linspace(0.014, 0.050, 5)
        for xv in xs:
            pts.append((side * xv, 0.030 + 0.006 * np.sin(np.pi * (xv - 0.014) / 0.036), "front"))
    for yv in (0.012, -0.003, -0.018, -0.032):  # 27-30 nose bridge to tip
        pts.append((0.0, yv, "front"))
    for xv in (-0.012, -0.006, 0.0, 0.006, 0.012):  # 31-35 nostril base
        pts.append((xv, -0.041, "front"))
    for side in (-1, 1):  # 36-41 right eye, 42-47 left eye
        cx = side * sh.eye_x
        # Both eyes run left to right across the upper lid, back along the lower one.
        ring = [(-1, 0), (-0.4, 1), (0.4, 1), (1, 0), (0.4, -1), (-0.4, -1)]
        for rx, ry in ring:
            pts.append((cx + rx * 0.011, sh.eye_y + ry * 0.004, "front"))
    m, xc = sh.mouth_y, sh.mouth_half_width
    # 48-59 outer lips, on the vermilion border (the albedo's), corner to corner over the top
    # and back along the bottom; (rx, side): x as a share of the half width, +1 above the line
    outer = [(-1.0, 0), (-0.6, 1), (-0.25, 1), (0.0, 1), (0.25, 1), (0.6, 1), (1.0, 0)]
    outer += [(0.6, -1), (0.3, -1), (0.0, -1), (-0.3, -1), (-0.6, -1)]
    for rx, side in outer:
        above, below = vermilion_border(rx * xc)
        pts.append(
            (rx * xc, m + float(above if side > 0 else -below if side < 0 else 0.0), "front")
        )
    inner = [
        (-0.9, "corner"),
        (-0.4, "upper"),
        (0.0, "upper"),
        (0.4, "upper"),
        (0.9, "corner"),
        (0.4, "lower"),
        (0.0, "lower"),
        (-0.4, "lower"),
    ]
    for rx, which in inner:  # 60-67 inner lips
        pts.append((rx * xc, m, which))
    return pts


@lru_cache(maxsize=1)
def landmark_vertices() -> np.ndarray:
    """(68,) int64: the GT mesh vertex carrying each iBUG-68 landmark (same for every viseme)."""
    topo = topology()
    rest = topo["rest"]
    skin = topo["part"] == SKIN
    front = skin & (rest[:, 2] > 0.03) & ~topo["is_lower"]
    upper = topo["is_upper_slit"]
    lower = topo["is_lower"]
    out = []
    for x, y, which in _landmark_targets():
        pool = {"front": front, "upper": upper, "lower": lower, "corner": upper}[which]
        cand = np.flatnonzero(pool)
        d = (rest[cand, 0] - x) ** 2 + (rest[cand, 1] - y) ** 2
        if which == "front":
            d = d - 1e-6 * rest[cand, 2]  # ties: the outermost surface
        out.append(cand[np.argmin(d)])
    return np.array(out, np.int64)


def landmarks(viseme: str) -> np.ndarray:
    """(68, 3) float64: iBUG-68 landmark positions of a viseme, scanner frame, metres."""
    return mesh(viseme).vertices[landmark_vertices()]


def landmarks_json(viseme: str, noise_m: float = 0.0, seed: int = 0) -> dict:
    """The landmarks contract's JSON ({"scheme": "ibug68", "points": {...}}), optionally noisy
    (as if picked by hand); only points the scanner can see are included."""
    pts = landmarks(viseme)
    rng = np.random.default_rng([seed, zlib.crc32(viseme.encode())])
    pts = pts + rng.normal(0.0, noise_m, pts.shape) if noise_m > 0 else pts
    return {
        "scheme": "ibug68",
        "points": {str(i): [round(float(c), 6) for c in p] for i, p in enumerate(pts)},
    }
