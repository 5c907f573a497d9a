"""Export: the talking face as one glTF 2.0 binary (animation.glb) that animation tools open.

Inputs:  fitted    {viseme: fitted.npz}, template topology (teeth, tongue, cavity included)
         neutral   fit[neutral]'s fitted.npz: the base mesh
         atlas     atlas.npz: uv (OpenGL, v up), faces_uv, vertex_of_uv
         textures  {viseme: texture.exr} (texture[v]): every viseme's texture, linear
         texture_pngs  {viseme: texture.png} (texture[v]): the same as 8-bit sRGB
         coverage  {viseme: coverage.png} (bake[v]): which texels each photo saw
         weights   weights.npy, (n_frames, n_visemes), columns in the visemes' order
Settings: render.fps, render.texture_px
Outputs: animation  animation.glb
         texture    glb_texture.png: the texture the glb's material shows (below)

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

A viewer draws one texture at every weight, so the material's is the neutral's skin with the
mouth's inside (teeth, tongue, cavity) pooled over the visemes whose mouths are open (each
texel's median over those whose photo saw it, `visemesh.texture.teeth.with_pooled_interior`,
over all of them where none did): the neutral's closed mouth
never showed them, and its own interior texels are the lips' pink. Every viseme's own texture
is in the file too, for a viewer that blends textures with the weights as the paper does:
image i + 1 is viseme i's (named after it), and the material's
`extras.visemeTextures` lists their texture indices in the morph targets' order.

The file is written by a small GLB writer (visemesh/rendering/gltf.py: JSON chunk + one binary
buffer), so its bytes depend only on the inputs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline import InputError, Stage, StageContext
from visemesh.artefacts import (
    read_atlas,
    read_coverage,
    read_every_fitted,
    read_fitted,
    read_texture,
    read_weights,
)
from visemesh.geometry.head_frame import head_frame
from visemesh.registration.generic_face import SKIN
from visemesh.rendering.gltf import Params, build_gltf, glb_bytes
from visemesh.texture.atlas import rasterise_atlas, texel_parts
from visemesh.texture.bake import SEEN
from visemesh.texture.images import srgb_encode, write_png
from visemesh.texture.teeth import OPEN_MIN_M, mouth_opening_m, with_pooled_interior

VERSION = 3  # bump when the same inputs and params would give other bytes


def viewer_texture(
    ctx: StageContext,
    visemes: tuple[str, ...],
    textures: dict,
    meshes: list[np.ndarray],
    neutral_mesh,
    neutral: str,
    atlas,
) -> tuple[bytes, int]:
    """The PNG bytes of the material's texture (module docstring), written to output
    `texture`, and how many interior texels were pooled."""
    size = int(ctx.setting("render.texture_px"))
    landmarks = np.asarray(neutral_mesh.landmarks)
    opened = [
        v
        for v, m in zip(visemes, meshes)
        if min(landmarks[62], landmarks[66]) >= 0 and mouth_opening_m(m, landmarks) >= OPEN_MIN_M
    ]
    raster = rasterise_atlas(atlas.uv, atlas.faces_uv, size)
    parts = texel_parts(raster, neutral_mesh.faces, neutral_mesh.part)
    interior = np.zeros(size * size, bool)
    interior[raster.texel[parts != SKIN]] = True
    in_atlas = np.zeros(size * size, bool)
    in_atlas[raster.texel] = True
    fix = "re-run texture"
    coverage = ctx.input("coverage") or {}
    texture, taken = with_pooled_interior(
        read_texture(Path(textures[neutral]), size, fix),
        [read_texture(Path(textures[v]), size, fix) for v in opened],
        interior.reshape(size, size),
        in_atlas.reshape(size, size),
        [read_coverage(Path(coverage[v]), size) == SEEN for v in opened]
        if all(v in coverage for v in opened)
        else None,
    )
    write_png(ctx.output("texture"), np.rint(srgb_encode(texture) * 255).astype(np.uint8))
    return ctx.output("texture").read_bytes(), taken


def run(ctx: StageContext, params: Params) -> None:
    visemes = tuple(ctx.items("visemes"))
    meshes = [m.vertices for m in read_every_fitted(ctx.input("fitted"), visemes, "export")]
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
    png, viseme_pngs = None, None
    textures, pngs = ctx.input("textures") or {}, ctx.input("texture_pngs") or {}
    if textures:
        lacking = [v for v in visemes if v not in textures or v not in pngs]
        if lacking:
            raise InputError(f"export: no texture for viseme(s) {lacking}; run texture for them")
        png, taken = viewer_texture(
            ctx, visemes, textures, meshes, neutral_mesh, visemes[matches[0]], atlas
        )
        ctx.log.info("the viewer's texture: %d mouth-interior texels pooled", taken)
        viseme_pngs = [Path(pngs[v]).read_bytes() for v in visemes]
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
        viseme_pngs,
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
        "textures": "texture.texture",
        "texture_pngs": "texture.texture_png",
        "coverage": "bake.coverage",
        "weights": "timeline.weights",
    },
    outputs={"animation": "animation.glb", "texture": "glb_texture.png"},
    settings=("render.fps", "render.texture_px"),
    publish={"animation": "animation.glb"},
    run=run,
)
