"""Meshes: each fitted viseme as a PLY with the shared atlas's UVs, for users' tools.

Inputs:  fitted  fitted.npz (fit[v])
         atlas   atlas.npz (uv_atlas)
Outputs: mesh    mesh.ply: binary PLY, metres, scanner frame, per-vertex u v. A PLY carries one
                 UV per vertex, so vertices on a UV seam are repeated (vertex_of_uv says which
                 template vertex each row is); the triangles are the template's, in its order.
Published as out/<session>/meshes/<viseme>.ply.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline import Stage, StageContext

from visemesh.formats import Points, write_ply

VERSION = 1


@dataclass(frozen=True)
class Params:
    pass


# a head whose forward or up is further than this from the convention's +z, +y is filmed in
# its own frame (a depth camera's scans: +y down, the face toward -z): render's camera and
# export's root node then turn to the head's own
OWN_FRAME_DEG = 30.0


def head_frame(vertices: Points, landmarks: np.ndarray | None) -> np.ndarray | None:
    """(3, 3) rows: the head's right (eye corner 36 to 45), up (chin 8 to the eyes' middle,
    made square to right) and forward, from a fitted mesh's iBUG landmark vertices; None where
    the template lacks those landmarks, or where the head keeps the convention (within
    OWN_FRAME_DEG of +x, +y, +z: the camera then stays as it always was)."""
    if landmarks is None or len(landmarks) < 48 or min(landmarks[[8, 36, 45]]) < 0:
        return None
    v = np.asarray(vertices, np.float64)
    eyes = [i for i in range(36, 48) if landmarks[i] >= 0]
    right = v[landmarks[45]] - v[landmarks[36]]
    right /= np.linalg.norm(right)
    up = v[landmarks[eyes]].mean(axis=0) - v[landmarks[8]]
    up -= (up @ right) * right
    up /= np.linalg.norm(up)
    axes = np.stack([right, up, np.cross(right, up)])
    limit = np.cos(np.radians(OWN_FRAME_DEG))
    return None if axes[1, 1] > limit and axes[2, 2] > limit else axes


def split_at_seams(vertices: np.ndarray, vertex_of_uv: np.ndarray) -> np.ndarray:
    """(k, 3): the mesh vertex of each UV vertex."""
    return np.asarray(vertices)[np.asarray(vertex_of_uv)]


def run(ctx: StageContext, params: Params) -> None:
    with np.load(ctx.input("fitted"), allow_pickle=False) as z:
        vertices = z["vertices"]
    with np.load(ctx.input("atlas"), allow_pickle=False) as a:
        uv, faces_uv, vmap = a["uv"], a["faces_uv"], a["vertex_of_uv"]
    write_ply(ctx.output("mesh"), split_at_seams(vertices, vmap), uv=uv, faces=faces_uv)


STAGE = Stage(name="meshes", version=VERSION, params=Params, over="visemes", run=run,
              inputs={"fitted": "fit.fitted", "atlas": "uv_atlas.atlas"},
              outputs={"mesh": "mesh.ply"}, publish={"mesh": "meshes/{viseme}.ply"})
