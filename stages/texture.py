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

An open mouth (`teeth.OPEN_MIN_M`) takes its upper teeth's texels from `teeth`. A closed one
keeps bake's: its teeth show only where its fit leaves a gap the person's lips do not, and
there the lip colour bake gave them hides it (the demo's sil lost 0.9 dB with another
viseme's teeth, PP 0.4).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import InputError, Stage, StageContext

from stages.bake import OUTSIDE, load_npz, pull_push, read_coverage, read_texture
from visemesh.formats import write_json
from visemesh.texture.images import read_png, srgb_encode, write_exr, write_png
from stages.teeth import OPEN_MIN_M, mouth_opening_m

VERSION = 1


@dataclass(frozen=True)
class Params:
    pass


def with_pooled_teeth(texture: np.ndarray, teeth: np.ndarray, known: np.ndarray,
                      in_atlas: np.ndarray) -> tuple[np.ndarray, int]:
    """`texture` (size, size, 3) with the texels `known` ((size, size) bool: the upper teeth's)
    taken from `teeth`; the texels outside the atlas's charts (`in_atlas` (size, size) bool:
    False) filled again from the charts (pull-push), so that sampling across a chart's border
    finds the new colours. Returns (texture, texels taken)."""
    take = np.flatnonzero(np.asarray(known, bool))
    if len(take) == 0:
        return np.asarray(texture, np.float32), 0
    size = texture.shape[0]
    out = np.asarray(texture, np.float32).reshape(-1, 3).copy()
    out[take] = np.asarray(teeth, np.float32).reshape(-1, 3)[take]
    return pull_push(out.reshape(size, size, 3), np.asarray(in_atlas, bool)), int(len(take))


def run(ctx: StageContext, params: Params) -> None:
    size = int(ctx.setting("render.texture_px"))
    texture = read_texture(ctx.input("baked"), size, f"re-run bake[{ctx.item}]")
    fitted = load_npz(ctx.input("fitted"), ("vertices", "landmarks"), "fitted mesh")
    opening = mouth_opening_m(fitted)
    taken = 0
    if opening >= OPEN_MIN_M:
        teeth = read_texture(ctx.input("teeth"), size, "re-run teeth")
        known = read_png(Path(ctx.input("teeth_known")), fix="re-run teeth")[..., 0] > 127
        if known.shape != (size, size):
            raise InputError(f"teeth_known.png: not {size} px; re-run teeth")
        in_atlas = read_coverage(Path(ctx.input("coverage")), size) != OUTSIDE
        texture, taken = with_pooled_teeth(texture, teeth, known, in_atlas)
    write_exr(ctx.output("texture"), texture, half=True)
    write_png(ctx.output("texture_png"), np.rint(srgb_encode(texture) * 255).astype(np.uint8))
    ctx.log.info("mouth opening %.1f mm, %d upper-teeth texels pooled", opening * 1e3, taken)
    write_json(ctx.output("report"), {"opening_mm": round(opening * 1e3, 3),
                                      "pooled_teeth_texels": taken})


STAGE = Stage(name="texture", version=VERSION, params=Params, over="visemes",
              inputs={"baked": "bake.texture", "coverage": "bake.coverage",
                      "fitted": "fit.fitted", "teeth": "teeth.teeth", "teeth_known": "teeth.known"},
              outputs={"texture": "texture.exr", "texture_png": "texture.png",
                       "report": "texture.json"},
              settings=("render.texture_px",),
              publish={"texture": "textures/{viseme}.exr", "texture_png": "textures/{viseme}.png"},
              tools=("OpenImageIO",),
              run=run)
