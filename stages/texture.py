"""Texture: each viseme's final texture, bake's with the upper teeth pooled over the open
visemes when its own mouth is open.

Inputs:  baked      texture.exr (bake[v]), linear, the shared atlas
         coverage   coverage.png (bake[v]): which texels lie in the atlas's charts
         fitted     fitted.npz (fit[v]): its mouth's opening
         teeth      teeth.exr and teeth_known.png (teeth): the upper teeth pooled over the
                    visemes, and which texels they are
Settings: render.texture_px
Outputs: texture    texture.exr (half float) and texture.png (sRGB 8-bit), the atlas of this
                    viseme that render, export and the contact sheet use
         report     texture.json: the opening, and how many texels took the pooled teeth

An open mouth (`visemesh.texture.teeth.OPEN_MIN_M`) takes its upper teeth's texels from
`teeth`. A closed one keeps bake's: its teeth show only where its fit leaves a gap the
person's lips do not, and there the lip colour bake gave them hides it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline import InputError, Stage, StageContext
from visemesh.artefacts import read_coverage, read_fitted, read_texture, write_texture
from visemesh.formats import write_json
from visemesh.texture.bake import OUTSIDE
from visemesh.texture.images import read_png
from visemesh.texture.teeth import OPEN_MIN_M, mouth_opening_m, with_pooled_teeth

VERSION = 1  # bump when the same inputs and params would give other bytes


@dataclass(frozen=True)
class Params:
    pass


def run(ctx: StageContext, params: Params) -> None:
    size = int(ctx.setting("render.texture_px"))
    texture = read_texture(ctx.input("baked"), size, f"re-run bake[{ctx.item}]")
    fitted = read_fitted(ctx.input("fitted"))
    opening = mouth_opening_m(fitted.vertices, fitted.landmarks)
    taken = 0
    if opening >= OPEN_MIN_M:
        teeth = read_texture(ctx.input("teeth"), size, "re-run teeth")
        known = read_png(Path(ctx.input("teeth_known")), fix="re-run teeth")[..., 0] > 127
        if known.shape != (size, size):
            raise InputError(f"teeth_known.png: not {size} px; re-run teeth")
        in_atlas = read_coverage(Path(ctx.input("coverage")), size) != OUTSIDE
        texture, taken = with_pooled_teeth(texture, teeth, known, in_atlas)
    write_texture(ctx.output("texture"), texture, preview=ctx.output("texture_png"))
    ctx.log.info("mouth opening %.1f mm, %d upper-teeth texels pooled", opening * 1e3, taken)
    write_json(
        ctx.output("report"), {"opening_mm": round(opening * 1e3, 3), "pooled_teeth_texels": taken}
    )


STAGE = Stage(
    name="texture",
    version=VERSION,
    params=Params,
    over="visemes",
    inputs={
        "baked": "bake.texture",
        "coverage": "bake.coverage",
        "fitted": "fit.fitted",
        "teeth": "teeth.teeth",
        "teeth_known": "teeth.known",
    },
    outputs={"texture": "texture.exr", "texture_png": "texture.png", "report": "texture.json"},
    settings=("render.texture_px",),
    publish={"texture": "textures/{viseme}.exr", "texture_png": "textures/{viseme}.png"},
    tools=("OpenImageIO",),
    run=run,
)
