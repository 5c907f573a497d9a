"""The real head bust of ../shared/data/real-head (Lee Perry-Smith's scan, CC BY 3.0) as range
scans: the whole bust (head, ears, neck, shoulders) seen by a scanner at the origin.

The file's units are not metres: 0.044 m a unit makes the head 156 mm broad at the nose's
height (3.54 units, ears included) and 126 mm from the nose tip to the crown (2.88 units), an
adult's. Its frame is +y up, the face toward +z; `bust_scan` places the nose tip 0.5 m in front
of the scanner (at z = -0.5), then turns and re-frames the scan as asked.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tests import geometry_data as gd
from tests.paths import SHARED_DATA
from visemesh.rendering.gltf import read_glb

BUST = SHARED_DATA / "real-head" / "LeePerrySmith.glb"
METRES_PER_UNIT = 0.044
_COMPONENTS = {5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3}


def load_bust(path: Path = BUST) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n, 3) float64 metres, +y up, facing +z; faces (m, 3) int64)."""
    gltf, blob = read_glb(Path(path).read_bytes())
    primitive = gltf["meshes"][0]["primitives"][0]

    def accessor(index: int) -> np.ndarray:
        acc = gltf["accessors"][index]
        view = gltf["bufferViews"][acc["bufferView"]]
        width = _WIDTH[acc["type"]]
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        data = np.frombuffer(blob, _COMPONENTS[acc["componentType"]], acc["count"] * width, start)
        return data.reshape(acc["count"], width)

    vertices = accessor(primitive["attributes"]["POSITION"]).astype(np.float64) * METRES_PER_UNIT
    faces = accessor(primitive["indices"]).reshape(-1, 3).astype(np.int64)
    return vertices, faces


def bust_scan(
    turn_deg: tuple[float, ...] = (0.0, 0.0),
    seed: int = 0,
    n_points: int = 60000,
    shoulders: bool = True,
) -> dict:
    """A scan of the bust as `geometry_data.sample_scan` gives it (keys points, clean, tri,
    normals), the head turned by (yaw, pitch[, roll]) degrees about its nose tip; without
    `shoulders`, what lies more than 0.16 m below the nose tip is left out of the scan."""
    vertices, faces = load_bust()
    tip = vertices[np.argmax(vertices[:, 2])]
    placed = (vertices - tip) @ gd.head_turn(*turn_deg).T + np.array([0.0, 0.0, -0.5])
    if not shoulders:
        keep = placed[faces].mean(axis=1)[:, 1] > -0.16
        faces = faces[keep]
    scan = gd.sample_scan(placed, faces, seed, n_points, face_only=False)
    scan["vertices"], scan["faces"] = placed, faces
    return scan


def bust_all_round(
    turn_deg: tuple[float, ...] = (0.0, 0.0), seed: int = 0, n_points: int = 60000
) -> dict:
    """A scan of the whole bust from every side, as a turntable gives it: points spread evenly
    over its surface (0.2 mm of noise along the normals), exported about its own centre (the
    bounding box's), the head turned by (yaw, pitch[, roll]) degrees first. Returns points
    and nose_tip (3,), where the bust's foremost vertex went."""
    vertices, faces = load_bust()
    tip = vertices[np.argmax(vertices[:, 2])]
    placed = (vertices - tip) @ gd.head_turn(*turn_deg).T
    centre = (placed.min(axis=0) + placed.max(axis=0)) / 2
    placed, nose = placed - centre, -centre
    rng = np.random.default_rng(seed)
    tri = placed[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(normal, axis=1)
    pick = rng.choice(len(faces), size=n_points, p=area / area.sum())
    r1, r2 = rng.random(n_points), rng.random(n_points)
    s = np.sqrt(r1)
    weights = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    points = (tri[pick] * weights[:, :, None]).sum(axis=1)
    unit = normal[pick] / np.maximum(area[pick], 1e-20)[:, None]
    points += unit * rng.normal(0.0, 0.0002, (n_points, 1))
    return {"points": points, "nose_tip": nose}
