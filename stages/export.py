"""Export: the talking face as one glTF 2.0 binary (animation.glb) that animation tools open.

Inputs:  fitted   {viseme: fitted.npz}, template topology (teeth, tongue, cavity included)
         neutral  fit[neutral]'s fitted.npz: the base mesh
         atlas    atlas.npz: uv (OpenGL, v up), faces_uv, vertex_of_uv
         texture  texture[neutral]'s texture.png: the neutral face's sRGB texture
         weights  weights.npy, (n_frames, n_visemes), columns in the visemes' order
Settings: render.fps
Outputs: animation  animation.glb

Method: glTF 2.0 morph targets (Khronos glTF 2.0 specification, section 3.7.2.2). The base mesh
is the neutral viseme; target v holds fitted_v - neutral per vertex, so with weights that sum to
1 the viewer's neutral + sum_v w_v * target_v equals render's linear blend sum_v w_v * fitted_v,
mouth interior included. One target per viseme in the inventory's order (the neutral's own
target is zero), named in ``mesh.extras.targetNames`` (the convention Blender and three.js read).
The weights animation samples timeline's weights at t = i / fps with LINEAR interpolation.
glTF vertices are the atlas's UV vertices (a seam splits a mesh vertex), texture coordinates
are flipped to glTF's top-left origin, and the material is unlit (KHR_materials_unlit): the
texture is the photographed, light-controlled skin. Metres, +y up, the face looks toward +z, as
glTF expects; the node moves the face's centre to the origin.

The file is written by a small GLB writer (visemesh/rendering/gltf.py: JSON chunk + one binary
buffer), so its bytes depend only on the inputs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline import InputError, Stage, StageContext
from visemesh.artefacts import read_atlas, read_fitted, read_weights
from visemesh.geometry.head_frame import head_frame
from visemesh.rendering.gltf import Params, build_gltf, glb_bytes

VERSION = 2  # bump when the same inputs and params would give other bytes


def run(ctx: StageContext, params: Params) -> None:
    visemes = tuple(ctx.items("visemes"))
    given = ctx.input("fitted") or {}
    missing = [v for v in visemes if v not in given]
    if missing:
        raise InputError(f"export: no fitted mesh for viseme(s) {missing}; run fit for them")
    meshes = [read_fitted(given[v]).vertices for v in visemes]
    if len({m.shape for m in meshes}) != 1:
        raise InputError(
            f"export: the fitted meshes differ in vertex count "
            f"{sorted({m.shape[0] for m in meshes})}; fit every viseme to one template"
        )
    neutral_mesh = read_fitted(ctx.input("neutral"))
    neutral = neutral_mesh.vertices
    axes = head_frame(neutral, neutral_mesh.landmarks)
    matches = [i for i, m in enumerate(meshes) if np.array_equal(m, neutral)]
    if not matches:
        raise InputError(
            f"{ctx.input('neutral')}: the neutral mesh is none of the fitted visemes; re-run fit"
        )
    atlas = read_atlas(ctx.input("atlas"))
    weights = read_weights(Path(ctx.input("weights")), visemes)
    texture = ctx.input("texture")
    png = Path(texture).read_bytes() if texture is not None else None
    gltf, blob = build_gltf(
        np.stack(meshes),
        matches[0],
        atlas.uv,
        atlas.faces_uv,
        atlas.vertex_of_uv,
        weights,
        float(ctx.setting("render.fps")),
        visemes,
        png,
        params,
        axes,
    )
    ctx.output("animation").write_bytes(glb_bytes(gltf, blob))
    ctx.log.info("exported %d morph targets, %d frames", len(visemes), len(weights))


STAGE = Stage(
    name="export",
    version=VERSION,
    params=Params,
    inputs={
        "fitted": "fit.fitted",
        "neutral": "fit[neutral].fitted",
        "atlas": "uv_atlas.atlas",
        "texture": "texture[neutral].texture_png",
        "weights": "timeline.weights",
    },
    outputs={"animation": "animation.glb"},
    settings=("render.fps",),
    publish={"animation": "animation.glb"},
    run=run,
)
