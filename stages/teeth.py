"""Teeth: the upper teeth's colours pooled over the visemes whose mouths are open.

Inputs:  textures   texture.exr of every viseme (bake[v]), linear, the shared atlas
         fitted     fitted.npz of every viseme (fit[v]): faces, parts and the mouth's opening
         atlas      atlas.npz (uv_atlas)
Settings: render.texture_px
Outputs: teeth      teeth.exr: each upper-teeth texel's median over the open visemes' textures
                    (the inner lips' midpoints, iBUG 62 and 66, at least OPEN_MIN_M apart); 0
                    elsewhere
         known      teeth_known.png: 255 where `teeth` holds a colour (none when no viseme's
                    mouth is open), else 0
         report     teeth.json: the texels pooled and the visemes they were pooled from

The upper teeth are one rigid object of one colour in every viseme, but a photo sees them only
where the lips leave them open to its camera, and never clear of the lips' edges (bake then
gives a mouth part the median of its samples near the edges). Where the lips hide them from
the camera, those samples are lip: the demo's RR and oh, photographed from 10 degrees above
their forward lips, got lip-red teeth where the render's camera sees the person's white ones.
The median over the open visemes is the colour most of them gave the teeth (stage `texture`
puts it on every open viseme). The lower row is left out: its placement on open visemes is
millimetres off, and its pooled colour showed where the person's lower teeth do not.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import InputError, Stage, StageContext
from visemesh.artefacts import read_atlas, read_fitted, read_texture, write_texture
from visemesh.formats import write_json
from visemesh.registration.generic_face import UPPER_TEETH
from visemesh.texture.atlas import rasterise_atlas, texel_parts
from visemesh.texture.images import write_png
from visemesh.texture.teeth import OPEN_MIN_M, mouth_opening_m, pool_texels

VERSION = 1  # bump when the same inputs and params would give other bytes


@dataclass(frozen=True)
class Params:
    pass


def run(ctx: StageContext, params: Params) -> None:
    size = int(ctx.setting("render.texture_px"))
    visemes = tuple(ctx.items("visemes"))
    textures_in, fitted_in = ctx.input("textures") or {}, ctx.input("fitted") or {}
    missing = [v for v in visemes if not textures_in.get(v) or not fitted_in.get(v)]
    if missing:
        raise InputError(
            f"teeth: no baked texture or fit for viseme(s) {missing}; run bake and fit for them"
        )
    fitted = {v: read_fitted(Path(fitted_in[v])) for v in visemes}
    opened = [
        v for v in visemes if mouth_opening_m(fitted[v].vertices, fitted[v].landmarks) >= OPEN_MIN_M
    ]
    textures = [read_texture(Path(textures_in[v]), size, f"re-run bake[{v}]") for v in opened]
    atlas = read_atlas(ctx.input("atlas"))
    raster = rasterise_atlas(atlas.uv, atlas.faces_uv, size)
    first = fitted[visemes[0]]  # every viseme has the template's topology
    texels = raster.texel[texel_parts(raster, first.faces, first.part) == UPPER_TEETH]
    image = np.zeros((size * size, 3), np.float32)
    mask = np.zeros(size * size, np.uint8)
    if textures and len(texels):
        image[texels] = pool_texels(textures, texels)
        mask[texels] = 255
    write_texture(ctx.output("teeth"), image.reshape(size, size, 3))
    write_png(ctx.output("known"), mask.reshape(size, size, 1))
    ctx.log.info("upper teeth pooled over %d open visemes", len(opened))
    write_json(
        ctx.output("report"), {"upper_teeth_texels": int(len(texels)), "pooled_from": opened}
    )


STAGE = Stage(
    name="teeth",
    version=VERSION,
    params=Params,
    inputs={"textures": "bake.texture", "fitted": "fit.fitted", "atlas": "uv_atlas.atlas"},
    outputs={"teeth": "teeth.exr", "known": "teeth_known.png", "report": "teeth.json"},
    settings=("render.texture_px",),
    tools=("OpenImageIO",),
    run=run,
)
