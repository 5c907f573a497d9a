"""Synthetic range scans for the geometry tests and bench: from the real ICT-FaceKit shapes,
and from the built-in template's own skin (`synthetic_scan`, with the short fit schedule `FAST`).

A "scan" is what a frontal range finder at the origin (looking down -z) sees of a face placed
around z = -0.5 m: area-uniform samples of the visible surface (a depth test per angular pixel),
0.2 mm noise along the ray, 1 % outliers, a few small holes. Everything is seeded.
"""

from __future__ import annotations

import json
import os

import numpy as np

from tests.paths import SHARED_DATA
from visemesh.registration.params import Params
from visemesh.registration.regions import skin_submesh

ICT = SHARED_DATA / "ict-facekit" / "ict_mouth.npz"
IN_CI = os.environ.get("CI") == "true"

# ICT expression weights standing in for the mpeg4 visemes (the shapes the lips take).
VISEME_SHAPES: dict[str, dict[str, float]] = {
    "sil": {},
    "PP": {"mouthPress_L": 0.6, "mouthPress_R": 0.6, "mouthRollLower": 0.3},
    "FF": {"mouthRollLower": 0.7, "mouthUpperUp_L": 0.3, "mouthUpperUp_R": 0.3, "jawOpen": 0.1},
    "aa": {"jawOpen": 0.6, "mouthLowerDown_L": 0.4, "mouthLowerDown_R": 0.4},
    "E": {
        "mouthStretch_L": 0.6,
        "mouthStretch_R": 0.6,
        "jawOpen": 0.25,
        "mouthSmile_L": 0.3,
        "mouthSmile_R": 0.3,
    },
    "oh": {"mouthFunnel": 0.7, "jawOpen": 0.35},
    "ou": {"mouthPucker": 0.9, "mouthFunnel": 0.3, "jawOpen": 0.1},
}
PLACE = np.array([0.0, 0.0, -0.62])  # ICT nose tip (z 0.131) ends near z = -0.49


def have_ict() -> bool:
    return ICT.is_file()


def load_ict():
    return np.load(ICT, allow_pickle=False)


def ict_shape(z, viseme: str) -> np.ndarray:
    v = z["vertices"].astype(np.float64).copy()
    for name, w in VISEME_SHAPES[viseme].items():
        v += w * z[f"delta_{name}"]
    return v + PLACE


def face_triangles(z) -> np.ndarray:
    """(m,) bool: triangles of ICT's face region (the skin a fit is judged on)."""
    regions = json.loads(str(z["regions_polygons"]))
    lo, hi = regions["face"]
    poly = z["face_polygon_index"]
    return (poly >= lo) & (poly <= hi)


def sample_scan(
    vertices: np.ndarray,
    faces: np.ndarray,
    seed: int,
    n_points: int = 60000,
    noise_m: float = 0.0002,
    outlier_frac: float = 0.01,
    holes: int = 4,
    hole_radius_m: float = 0.003,
    pixel_rad: float = 0.0008,
    face_only: bool = True,
):
    """Visible-surface sampling from a scanner at the origin; `face_only`: a field of view cut
    to the face (170 x 230 mm about the origin's axis), else all the scanner sees.

    Returns dict: points (n, 3) noisy with outliers, clean (n, 3) noise-free (NaN for
    outliers), tri (n,) source triangle (-1 for outliers), normals (n, 3) true normals.
    """
    rng = np.random.default_rng(seed)
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(fn, axis=1) / 2
    fn = fn / np.maximum(2 * area[:, None], 1e-20)
    centre = tri.mean(axis=1)
    facing = (fn * -centre).sum(1) > 0
    # the scanner's field of view: the face, not the back of the head or far down the neck
    fov = (np.abs(centre[:, 0]) < 0.085) & (centre[:, 1] > -0.11) & (centre[:, 1] < 0.12)
    if not face_only:
        fov = np.ones(len(faces), bool)
    prob = np.where(facing & fov, area, 0.0)
    m = 8 * n_points
    pick = rng.choice(len(faces), size=m, p=prob / prob.sum())
    r1, r2 = rng.random(m), rng.random(m)
    s = np.sqrt(r1)
    b = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    pts = (tri[pick] * b[:, :, None]).sum(1)
    # depth test per angular pixel: keep samples within 1 mm of the nearest one
    u = np.floor(pts[:, 0] / -pts[:, 2] / pixel_rad).astype(np.int64)
    v = np.floor(pts[:, 1] / -pts[:, 2] / pixel_rad).astype(np.int64)
    key = (u - u.min()) * (v.max() - v.min() + 1) + (v - v.min())
    rng_dist = np.linalg.norm(pts, axis=1)
    nearest = np.full(key.max() + 1, np.inf)
    np.minimum.at(nearest, key, rng_dist)
    visible = rng_dist < nearest[key] + 0.001
    idx = np.where(visible)[0]
    for _ in range(holes):
        c = pts[idx[rng.integers(len(idx))]]
        idx = idx[np.linalg.norm(pts[idx] - c, axis=1) > hole_radius_m]
    idx = np.sort(rng.choice(idx, size=min(n_points, len(idx)), replace=False))
    clean = pts[idx]
    ray = clean / np.linalg.norm(clean, axis=1, keepdims=True)
    noisy = clean + ray * rng.normal(0, noise_m, (len(idx), 1))
    n_out = int(outlier_frac * len(idx))
    out_pts = noisy[rng.integers(len(noisy), size=n_out)] + rng.uniform(-0.02, 0.02, (n_out, 3))
    return {
        "points": np.vstack([noisy, out_pts]),
        "clean": np.vstack([clean, np.full((n_out, 3), np.nan)]),
        "tri": np.concatenate([pick[idx], -np.ones(n_out, np.int64)]),
        "normals": np.vstack([fn[pick[idx]], np.zeros((n_out, 3))]),
    }


def head_turn(yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """(3, 3) rotation turning a head by yaw (about +y), then pitch (about +x), then roll
    (about +z, toward the scanner), degrees."""
    y, p, r = np.radians(yaw_deg), np.radians(pitch_deg), np.radians(roll_deg)
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return rz @ ry @ rx


def ict_case(
    viseme: str,
    seed: int = 0,
    n_points: int = 60000,
    landmark_noise_m: float = 0.0015,
    noise_m: float = 0.0002,
    turn_deg: tuple[float, ...] = (0.0, 0.0),
):
    """One ICT viseme: scan, true landmarks, perturbed landmarks, true mesh. noise_m is the
    scan's range noise; turn_deg (yaw, pitch[, roll]) turns the head about its placement
    first."""
    z = load_ict()
    v = ict_shape(z, viseme)
    if any(turn_deg):
        v = (v - PLACE) @ head_turn(*turn_deg).T + PLACE
    f = z["faces"]
    scan = sample_scan(v, f, seed, n_points, noise_m=noise_m)
    # each viseme its own landmark noise (one draw shared by all would put the same error on
    # the same landmark in every viseme)
    rng = np.random.default_rng([seed + 1000, list(VISEME_SHAPES).index(viseme)])
    true_lm = v[z["landmarks68"]]
    noisy_lm = true_lm + rng.normal(0, landmark_noise_m / np.sqrt(3), true_lm.shape)
    return {
        "scan": scan,
        "vertices": v,
        "faces": f,
        "face_tri": face_triangles(z),
        "true_landmarks": true_lm,
        "landmarks": noisy_lm,
    }


# a short fit schedule for the tests on the built-in template
FAST = Params(stiffness=(20.0, 3.0, 0.5), iterations_per_step=2, icp_iterations=10)


def synthetic_scan(template, seed=0, jaw_deg=0.0):
    """The template's own skin, widened 4 %, the face below the lips turned open by jaw_deg
    about a hinge level with iBUG 0/16 and 80 mm behind the lips (fading in over the 30 mm
    under the mouth), sampled + noise."""
    rng = np.random.default_rng(seed)
    ids, faces = skin_submesh(template)
    v = template["vertices"][ids].copy()
    v[:, 0] *= 1.04
    lm = template["landmarks"]
    tv = template["vertices"]
    below = v[:, 1] < tv[lm[62], 1] - 0.0005
    pivot_y, pivot_z = 0.5 * (tv[lm[0], 1] + tv[lm[16], 1]), tv[lm[62], 2] - 0.080
    ang = np.radians(jaw_deg) * np.clip((0.0 - v[below, 1]) / 0.03, 0, 1)
    ry, rz = v[below, 1] - pivot_y, v[below, 2] - pivot_z
    v[below, 1] = pivot_y + ry * np.cos(ang) - rz * np.sin(ang)
    v[below, 2] = pivot_z + ry * np.sin(ang) + rz * np.cos(ang)
    v = v + [0.0, 0.0, -0.52]
    tri = v[faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(faces), 20000, p=area / area.sum())
    b = rng.dirichlet([1, 1, 1], 20000)
    pts = (tri[pick] * b[:, :, None]).sum(1)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    pts += rng.normal(0, 0.0002, pts.shape)
    full = template["vertices"].copy()
    full[ids] = v
    return pts, fn[pick], full
