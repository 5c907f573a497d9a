"""Wavefront OBJ, read into the same `Ply` record as a PLY (points, normals, faces)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from pipeline import InputError
from visemesh.formats import Ply


def read_obj(path: Path) -> Ply:
    """Wavefront OBJ: ``v`` lines (x y z; a trailing colour is ignored), ``vn`` lines and ``f``
    lines (``v``, ``v/vt``, ``v//vn`` or ``v/vt/vn`` corners; polygons fanned into triangles;
    negative indices count from the end).

    Normals: where faces name them (``v//vn``), each vertex takes the normals its corners name
    (their normalised mean where a vertex has several, as at a hard edge); a file whose faces
    name none, or name each vertex's own, and has one ``vn`` per ``v`` (a point cloud, say)
    pairs them in order. Otherwise, where some vertex is left without one, normals are None.
    InputError names the file and line: a line that is not numbers, NaN or infinite
    coordinates, no vertices, a face naming a vertex or normal the file lacks."""
    path = Path(path)
    verts, norms, faces = [], [], []
    corner_normals: list[tuple[int, int]] = []  # (vertex, normal) named by a face corner
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror}); check the path") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        fields = line.split()
        if not fields or fields[0] not in ("v", "vn", "f"):
            continue
        if fields[0] == "f":
            try:
                corners = [corner.split("/") for corner in fields[1:]]
                idx = [int(c[0]) for c in corners]
                nidx = [int(c[2]) if len(c) > 2 and c[2] else None for c in corners]
            except ValueError:
                raise InputError(
                    f"{path}:{lineno}: a face index is not an integer in "
                    f"{line.strip()[:60]!r}; re-export the file"
                ) from None
            if len(idx) < 3:
                raise InputError(
                    f"{path}:{lineno}: a face needs at least 3 vertices; re-export the file"
                )
            idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
            faces += [(idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1)]
            for vertex, normal in zip(idx, nidx):
                if normal is None:
                    continue
                normal = normal - 1 if normal > 0 else len(norms) + normal
                if not 0 <= normal < len(norms):
                    raise InputError(
                        f"{path}:{lineno}: a face names normal {normal + 1}, but "
                        f"{len(norms)} 'vn' lines precede it; re-export the file"
                    )
                corner_normals.append((vertex, normal))
            continue
        if len(fields) < 4:
            raise InputError(
                f"{path}:{lineno}: '{fields[0]}' line has {len(fields) - 1} numbers, "
                f"at least 3 expected; re-export the file"
            )
        try:
            values = [float(f) for f in fields[1:4]]
        except ValueError:
            raise InputError(
                f"{path}:{lineno}: not a number in {line.strip()[:60]!r}; re-export the file"
            ) from None
        if fields[0] == "v" and not all(map(math.isfinite, values)):
            raise InputError(
                f"{path}:{lineno}: NaN or infinite coordinates in "
                f"{line.strip()[:60]!r}; remove the vertex or re-export the file"
            )
        (verts if fields[0] == "v" else norms).append(values)
    if not verts:
        raise InputError(f"{path}: no vertices ('v' lines) in this OBJ; re-export it")
    wrong = next((i for tri in faces for i in tri if not 0 <= i < len(verts)), None)
    if wrong is not None:
        raise InputError(
            f"{path}: a face names a vertex outside 1..{len(verts)} (index "
            f"{wrong + 1 if wrong >= 0 else wrong - len(verts)}); re-export it"
        )
    return Ply(
        points=np.array(verts, np.float64),
        normals=_obj_normals(len(verts), np.array(norms, np.float32), corner_normals),
        faces=np.array(faces, np.int32).reshape(-1, 3) if faces else None,
    )


def _obj_normals(
    n_vertices: int, normals: np.ndarray, corner_normals: list[tuple[int, int]]
) -> np.ndarray | None:
    """(n, 3) float32 per-vertex normals from an OBJ's ``vn`` list, or None (see `read_obj`)."""
    if not corner_normals:
        return normals.reshape(-1, 3) if len(normals) == n_vertices else None
    pairs = np.array(sorted(set(corner_normals)), np.int64)  # sorted by vertex
    if len(normals) == n_vertices and np.array_equal(pairs[:, 0], pairs[:, 1]):
        return normals.reshape(-1, 3)  # one per vertex, in order, as the faces say
    per_vertex = np.bincount(pairs[:, 0], minlength=n_vertices)
    if per_vertex.min() == 0:
        return None
    if per_vertex.max() == 1:
        return normals[pairs[:, 1]]
    summed = np.zeros((n_vertices, 3), np.float64)
    np.add.at(summed, pairs[:, 0], normals[pairs[:, 1]].astype(np.float64))
    length = np.linalg.norm(summed, axis=1, keepdims=True)
    return (summed / np.where(length > 0, length, 1.0)).astype(np.float32)
