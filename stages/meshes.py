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

from .formats import write_ply

VERSION = 1


@dataclass(frozen=True)
class Params:
    pass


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
