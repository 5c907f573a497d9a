"""Bake: each viseme's corrected photo into the shared UV atlas (the normalised texture).

Inputs:  photo        colour[v] photo_linear.exr, lin_rec709_scene
         fitted       fit[v] fitted.npz: vertices (n, 3) metres, faces (m, 3)
         atlas        uv_atlas atlas.npz: uv (k, 2), faces_uv (m, 3), vertex_of_uv (k,)
         calibration  session [camera] calibration: camera.json (OpenCV model, scanner frame)
         neutral      bake[neutral] texture.exr; None for the neutral viseme itself
         neutral_coverage  bake[neutral] coverage.png (which neutral texels its photo saw)
Settings: render.texture_px   texture side in texels (512 default, up to 4096)
Outputs: texture      texture.exr, half RGB linear, texture_px square, row 0 = top = v = 1
         texture_png  texture.png, 8-bit sRGB preview
         coverage     coverage.png, 8-bit grey per texel: 255 seen in this viseme's photo,
                      128 filled from the neutral texture, 64 inside the atlas but seen in no
                      photo (inpainted), 0 outside every chart (seam padding)
         report       bake.json: texel counts and fractions per code, per part, timing-free

Method
------
The paper normalises each viseme's texture to the neutral layout triangle by triangle: a texel
is carried by the two edge ratios (s, t) of its triangle. With one atlas shared by all visemes,
that is exactly what baking does:
1. Rasterise the atlas triangles in UV space once (cached per atlas and size): for each texel
   centre its triangle and barycentric coordinates (1 - s - t, s, t).
2. The texel's 3D point is the same (s, t) on the same triangle of this viseme's fitted mesh.
3. Project it through camera.json: x_cam = R X + t, pinhole, radial k1 k2 k3 and tangential
   p1 p2 distortion (OpenCV / Brown-Conrady), pixel (0, 0) the centre of the top-left pixel.
4. Visible if it lies in the photo, in front of the camera, within tolerance of the camera's
   depth buffer (every triangle of the fitted mesh, interior included, rasterised in distorted
   pixel space with depth interpolated as 1/z), not seen too obliquely, and not within
   outline_margin_m of the mesh's outline in the photo (a fit reaching a millimetre past the
   person's own outline there bakes the backdrop: the demo's chin). Where the photo's backdrop
   can be found (`backdrop_pixels`: the border's plain colour, reached from the border), the
   texels it shows are unseen instead, and the outline keeps no blind margin.
5. Bilinear sample of the photo. Skin texels not seen, or seen only within edge_margin_m of
   an occlusion edge of the photo or of a boundary between parts in it (`edge_pixels`: where
   fitting error gives them the other side's colour, the lips' rim against the cavity
   included), are taken from bake[neutral] where the neutral photo saw them, shifted by a
   smooth offset to this photo's light around them (at most NEUTRAL_OFFSET_MAX); the mouth's
   parts never are (the neutral's mouth is closed), and theirs is the wider
   mouth_edge_margin_m (the teeth's colour bleeds into the cavity's texels beside them).
   What is left is filled from known texels of the same part: skin by pull-push
   interpolation (Gortler et al. 1996), teeth, tongue and cavity by their median colour (a
   part seen clear of edges on fewer than MIN_PART_SEEN of its texels, as the upper teeth in
   a band between lip and cavity are, by the median of its samples near edges too; the
   cavity, the mouth's unlit back, by the median of the darker half: `part_fill`); then the
   empty atlas space around the charts (so that mipmaps and bilinear lookups across seams do
   not bleed black) from everything.

The code: visemesh.texture.camera (the camera model), atlas (the atlas raster), visibility
(depth buffer, edges, outline, backdrop), fill (pull-push, per part) and bake.

Gortler, S. J., Grzeszczuk, R., Szeliski, R., Cohen, M. F. (1996). The Lumigraph. SIGGRAPH.
"""

from __future__ import annotations

import numpy as np

from pipeline import InputError, Stage, StageContext
from visemesh.artefacts import (
    read_atlas,
    read_camera,
    read_coverage,
    read_fitted,
    read_texture,
    write_texture,
)
from visemesh.formats import write_json
from visemesh.registration.generic_face import PART_NAMES
from visemesh.texture.atlas import rasterise_atlas, texel_parts
from visemesh.texture.bake import FROM_NEUTRAL, INPAINTED, OUTSIDE, SEEN, Params, bake_texture
from visemesh.texture.images import read_exr, write_png

VERSION = 36  # bump when the same inputs and params would give other bytes

MAX_TEXTURE_PX = 4096


def check(inputs, setting, params: Params) -> None:
    """Before anything runs: camera.json parses and holds a whole camera."""
    read_camera(inputs.get("calibration"))


def run(ctx: StageContext, params: Params) -> None:
    size = int(ctx.setting("render.texture_px"))
    if not 16 <= size <= MAX_TEXTURE_PX:
        raise InputError(f"session [render] texture_px = {size}: must be 16..{MAX_TEXTURE_PX}")
    cam = read_camera(ctx.input("calibration"))
    photo = read_exr(ctx.input("photo"))
    if photo.shape[:2] != (cam.height, cam.width):
        raise InputError(
            f"photo for {ctx.item}: {photo.shape[1]}x{photo.shape[0]} px, but "
            f"camera.json says {cam.width}x{cam.height}; use the calibration of "
            f"the camera and resolution that took the photos"
        )
    fitted = read_fitted(ctx.input("fitted"))
    atlas = read_atlas(ctx.input("atlas"))
    neutral_path = ctx.input("neutral")
    neutral = neutral_seen = None
    if neutral_path is not None:
        neutral = read_texture(neutral_path, size, "re-run bake for the neutral")
        neutral_seen = read_coverage(ctx.input("neutral_coverage"), size) == SEEN
    raster = rasterise_atlas(atlas.uv, atlas.faces_uv, size)
    parts = texel_parts(raster, fitted.faces, fitted.part)
    texture, coverage = bake_texture(
        photo,
        fitted.vertices,
        fitted.faces,
        atlas.uv,
        atlas.faces_uv,
        cam,
        size,
        neutral,
        params,
        neutral_seen,
        fitted.part,
        parts,
    )
    write_texture(ctx.output("texture"), texture, preview=ctx.output("texture_png"))
    write_png(ctx.output("coverage"), coverage)
    codes = coverage.reshape(-1)[raster.texel]
    in_atlas = len(raster.texel)
    report = {
        "texture_px": size,
        "texels_in_atlas": int(in_atlas),
        "seen_fraction": round(float((codes == SEEN).mean()) if in_atlas else 0.0, 6),
        "from_neutral_fraction": round(
            float((codes == FROM_NEUTRAL).mean()) if in_atlas else 0.0, 6
        ),
        "inpainted_fraction": round(float((codes == INPAINTED).mean()) if in_atlas else 0.0, 6),
        "seen_fraction_by_part": {
            PART_NAMES.get(int(p), str(int(p))): round(float((codes[parts == p] == SEEN).mean()), 6)
            for p in np.unique(parts)
        },
        "coverage_codes": {
            "seen": SEEN,
            "from_neutral": FROM_NEUTRAL,
            "inpainted": INPAINTED,
            "outside_atlas": OUTSIDE,
        },
    }
    ctx.log.info("seen %.1f%% of %d texels", 100 * report["seen_fraction"], in_atlas)
    write_json(ctx.output("report"), report)


STAGE = Stage(
    name="bake",
    version=VERSION,
    params=Params,
    over="visemes",
    inputs={
        "photo": "colour.photo_linear",
        "fitted": "fit.fitted",
        "atlas": "uv_atlas.atlas",
        "calibration": "session:camera.calibration",
        "neutral": "bake[neutral].texture",
        "neutral_coverage": "bake[neutral].coverage",
    },
    outputs={
        "texture": "texture.exr",
        "texture_png": "texture.png",
        "coverage": "coverage.png",
        "report": "bake.json",
    },
    settings=("render.texture_px",),
    publish={"coverage": "textures/{viseme}.coverage.png"},
    tools=("OpenImageIO",),
    run=run,
    check=check,
)
