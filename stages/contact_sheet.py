"""Contact sheet: every viseme's baked texture side by side, captioned with its colour error.

Inputs:  textures  texture[*] texture.png (bake's, with the pooled teeth), {viseme: path} in
                   inventory order
         colour    colour[*] colour.json, {viseme: path}
Outputs: sheet     contact_sheet.png, 8-bit sRGB; one tile per viseme, captioned
                   "<viseme>  dE00 <before> -> <after>" (mean dE2000 of the chart) and the
                   share of texels seen in that viseme's own photo
         (published as out/<session>/contact_sheet.png)

Method (visemesh/rendering/contact_sheet.py): thumbnails by box filtering (the textures are square and texture_px is a multiple of
the tile for the usual sizes), captions drawn with Pillow's built-in font, so the bytes do not
depend on the fonts of the machine.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from pipeline import Stage, StageContext
from visemesh.params_check import check_params
from visemesh.rendering.contact_sheet import compose
from visemesh.texture.images import read_png, write_png

VERSION = 1  # bump when the same inputs and params would give other bytes


@dataclass(frozen=True)
class Params:
    tile_px: int = 256
    columns: int = 5

    def __post_init__(self) -> None:
        check_params(self, counts=("tile_px", "columns"))


def run(ctx: StageContext, params: Params) -> None:
    textures, reports = ctx.input("textures"), ctx.input("colour")
    bakes = ctx.input("bake_reports")
    tiles = []
    for viseme in ctx.items("visemes"):
        colour = json.loads(Path(reports[viseme]).read_text(encoding="utf-8"))
        bake = json.loads(Path(bakes[viseme]).read_text(encoding="utf-8"))
        chart = (
            "neutral's chart"
            if colour.get("correction_from")
            else f"dE00 {colour['de2000_before']['mean']:.1f} -> "
            f"{colour['de2000_after']['mean']:.2f}"
        )
        caption = f"{chart}  seen {100 * bake['seen_fraction']:.0f}%"
        tiles.append((viseme, read_png(textures[viseme], fix="re-run bake")[..., :3], caption))
    write_png(ctx.output("sheet"), compose(tiles, params.tile_px, params.columns))


STAGE = Stage(
    name="contact_sheet",
    version=VERSION,
    params=Params,
    inputs={
        "textures": "texture.texture_png",
        "colour": "colour.report",
        "bake_reports": "bake.report",
    },
    outputs={"sheet": "contact_sheet.png"},
    publish={"sheet": "contact_sheet.png"},
    tools=("pillow",),
    run=run,
)
