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

from pipeline import Stage, StageContext
from visemesh.artefacts import read_atlas, read_fitted
from visemesh.formats import write_ply
from visemesh.geometry.uv import split_at_seams

VERSION = 1  # bump when the same inputs and params would give other bytes


@dataclass(frozen=True)
class Params:
    pass


def run(ctx: StageContext, params: Params) -> None:
    fitted = read_fitted(ctx.input("fitted"))
    atlas = read_atlas(ctx.input("atlas"))
    write_ply(
        ctx.output("mesh"),
        split_at_seams(fitted.vertices, atlas.vertex_of_uv),
        uv=atlas.uv,
        faces=atlas.faces_uv,
    )


STAGE = Stage(
    name="meshes",
    version=VERSION,
    params=Params,
    over="visemes",
    run=run,
    inputs={"fitted": "fit.fitted", "atlas": "uv_atlas.atlas"},
    outputs={"mesh": "mesh.ply"},
    publish={"mesh": "meshes/{viseme}.ply"},
)
