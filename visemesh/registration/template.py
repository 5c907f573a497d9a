"""A user's face template: read and validated (`load_user_template`), or the built-in's name.

A user template is an OBJ/PLY triangle mesh in metres with a landmarks JSON of vertex indices
(`read_template_landmarks`); it is refused, with a one-line InputError naming the file and the
fix, without every landmark the fit needs (`REQUIRED_LANDMARKS`), with an edge shared by more
than two triangles, or without a lip opening (a boundary loop through the inner-lip landmarks
62 and 66: `boundary_loops`, `validate_template`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline import InputError
from visemesh.formats import read_ply
from visemesh.geometry.obj import read_obj
from visemesh.registration.generic_face import SKIN

BUILTIN = "builtin:generic-face"
REQUIRED_LANDMARKS = (8, 27, 30, 33, 36, 39, 42, 45, 48, 51, 54, 57, 62, 66)


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """The boundary loops of a triangle mesh, as ordered vertex arrays."""
    half = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    # A half-edge is on the boundary when its twin (b, a) is no half-edge: as codes a * n + b.
    n = int(half.max()) + 1 if len(half) else 0
    twin = np.isin(half[:, 1] * n + half[:, 0], half[:, 0] * n + half[:, 1])
    nxt = {}
    for a, b in half[~twin].tolist():
        nxt[a] = b
    loops, seen = [], set()
    for start in sorted(nxt):
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen and v in nxt:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        loops.append(np.array(loop, np.int32))
    return loops


def validate_template(
    vertices: np.ndarray, faces: np.ndarray, landmarks: np.ndarray, name: str
) -> np.ndarray:
    """Check a user template; return its mouth loop. Raises InputError naming `name`."""
    if len(vertices) < 100 or len(faces) < 100:
        raise InputError(
            f"{name}: {len(vertices)} vertices, {len(faces)} triangles; a face "
            f"template needs at least 100 of each"
        )
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise InputError(
            f"{name}: a face indexes vertex {int(faces.max())}, the mesh has "
            f"{len(vertices)}; re-export the mesh"
        )
    missing = [i for i in REQUIRED_LANDMARKS if landmarks[i] < 0]
    if missing:
        raise InputError(
            f"{name}: landmarks {missing} (iBUG-68) are missing; the fit needs "
            f"{list(REQUIRED_LANDMARKS)}; add them to the landmarks JSON"
        )
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    # edges as codes a * n + b: the same order as unique rows, without their slow sort
    n = len(vertices)
    u, c = np.unique(e[:, 0].astype(np.int64) * n + e[:, 1], return_counts=True)
    if np.any(c > 2):
        a, b = divmod(int(u[np.argmax(c > 2)]), n)
        raise InputError(
            f"{name}: {int((c > 2).sum())} non-manifold edges (e.g. {a}-{b} is "
            f"shared by more than two triangles); repair the mesh (MeshLab: "
            f"Repair non-manifold edges)"
        )
    for loop in boundary_loops(faces):
        if landmarks[62] in loop and landmarks[66] in loop:
            return loop
    raise InputError(
        f"{name}: no lip opening: landmarks 62 and 66 (inner lips) must lie on one "
        f"boundary loop between the lips; cut the mesh between the lips"
    )


def load_user_template(mesh_path: Path, landmarks_path: Path | None) -> dict[str, np.ndarray]:
    """Read and validate a user template (OBJ/PLY + landmarks JSON of vertex indices)."""
    mesh_path = Path(mesh_path)
    if mesh_path.suffix.lower() == ".obj":
        obj = read_obj(mesh_path)
        v, f = obj.points, obj.faces
        if f is None:
            raise InputError(f"{mesh_path}: no faces ('f' lines); the template needs a mesh")
    elif mesh_path.suffix.lower() == ".ply":
        ply = read_ply(mesh_path)
        v, f = ply.points, ply.faces
        if f is None:
            raise InputError(f"{mesh_path}: a point cloud, not a mesh; the template needs faces")
    else:
        raise InputError(f"{mesh_path}: unknown mesh format {mesh_path.suffix!r}; use .obj or .ply")
    if landmarks_path is None:
        raise InputError(
            f"{mesh_path}: a user template needs [template] landmarks = a JSON of "
            f"iBUG-68 vertex indices"
        )
    lm = read_template_landmarks(Path(landmarks_path), len(v))
    extent = float(np.ptp(v, axis=0).max()) if len(v) else 0.0
    if extent > 2.0:
        raise InputError(
            f"{mesh_path}: the mesh spans {extent:.1f} units; a face in metres spans "
            f"about 0.2; scale it (millimetres: multiply by 0.001)"
        )
    loop = validate_template(v, f, lm, str(mesh_path))
    return {
        "vertices": v,
        "faces": f.astype(np.int32),
        "part": np.full(len(v), SKIN, np.uint8),
        "landmarks": lm,
        "mouth_loop": loop.astype(np.int32),
    }


def read_template_landmarks(path: Path, n_vertices: int) -> np.ndarray:
    """A user template's landmarks JSON ``{"scheme": "ibug68", "points": {"48": vertex_index}}``
    as (68,) int32, a vertex per iBUG-68 point, -1 where none; InputError names the file."""
    expected = '{"scheme": "ibug68", "points": {"48": vertex_index, ...}}'
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(
            f"{path}: cannot read template landmarks ({exc}); write JSON like {expected}"
        ) from None
    points = data.get("points") if isinstance(data, dict) else None
    if not isinstance(points, dict) or data.get("scheme", "ibug68") != "ibug68":
        raise InputError(f"{path}: template landmarks must be an object like {expected}")
    lm = -np.ones(68, np.int32)
    for key, index in points.items():
        if not (key.isdecimal() and int(key) <= 67):
            raise InputError(
                f"{path}: landmark {key!r} is not an iBUG-68 index 0..67; write "
                f"JSON like {expected}"
            )
        # -1 is the template.npz contract's "none"
        if not isinstance(index, int) or isinstance(index, bool) or not -1 <= index < n_vertices:
            raise InputError(
                f"{path}: landmark {key} is {index!r}, not a vertex index "
                f"0..{n_vertices - 1} of the mesh; use the mesh's vertex numbers "
                f"(from 0)"
            )
        lm[int(key)] = index
    return lm


def template_path(spec: Path | str | None) -> Path | None:
    """The user template's mesh file, or None for the built-in; InputError for an unknown
    built-in name."""
    if spec is None or str(spec) == BUILTIN:
        return None
    if str(spec).startswith("builtin:"):
        raise InputError(
            f"session [template] mesh = {str(spec)!r} is not a built-in; use "
            f"{BUILTIN!r} or an OBJ/PLY mesh"
        )
    return Path(spec)
