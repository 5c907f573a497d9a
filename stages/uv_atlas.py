"""UV atlas: one texture layout for every viseme, cut and packed once on the neutral fit.

Inputs:  fitted   fitted.npz of the neutral viseme (fit[neutral])
Outputs: atlas    atlas.npz: uv (k, 2) float32 in [0, 1] (v up, OpenGL), faces_uv (m, 3) int32
                  indices into uv (same triangle order as the template), vertex_of_uv (k,) int32
                  (the mesh vertex of each uv vertex: xatlas's vmapping)
         report   uv_atlas.json: charts, atlas size, utilisation, padding

Method (visemesh/geometry/uv.py): xatlas (Young's port of thekla_atlas: segment into charts,
LSCM/ABF parameterisation, pack), run on a Taubin-smoothed copy of the neutral fit (Taubin 1995,
lambda/mu smoothing, which does not shrink): the fit's sub-millimetre creases and scan noise
otherwise make xatlas's normal-deviation cost split the face into hundreds of tiny charts (about
420 on the demo) that bake and filter badly; smoothed, with a lower normal-deviation weight and
a higher chart cost and no straightness cost (the costliest to evaluate), it gives 30-190
charts (33 on the demo's neutral) in under a second. The UVs are only a layout, so the
smoothing changes no geometry that other stages see. Pack resolution = texture_px so the padding
(in texels) is honoured at the size the textures are baked; padding grows with texture_px (2
texels at 512) so that bilinear lookups and mipmaps do not bleed across charts. Every triangle,
the mouth interior included, gets UVs. Because the neutral layout is reused for every viseme, a
texel means the same point of the face in every texture (the paper's normalisation to the
neutral face).
"""

from __future__ import annotations

from pipeline import Stage, StageContext
from visemesh.artefacts import Atlas, read_fitted, write_atlas
from visemesh.formats import write_json
from visemesh.geometry.uv import Params, build_atlas

VERSION = 3  # bump when the same inputs and params would give other bytes


def run(ctx: StageContext, params: Params) -> None:
    fitted = read_fitted(ctx.input("fitted"))
    px = int(ctx.setting("render.texture_px"))
    padding = max(1, int(round(params.padding_px_per_512 * px / 512)))
    uv, faces_uv, vmap, info = build_atlas(fitted.vertices, fitted.faces, px, padding, params)
    write_atlas(ctx.output("atlas"), Atlas(uv, faces_uv, vmap))
    write_json(ctx.output("report"), info)
    ctx.log.info("%d charts, utilisation %.2f", info["charts"], info["utilization"])


STAGE = Stage(
    name="uv_atlas",
    version=VERSION,
    params=Params,
    run=run,
    inputs={"fitted": "fit[neutral].fitted"},
    settings=("render.texture_px",),
    outputs={"atlas": "atlas.npz", "report": "uv_atlas.json"},
    tools=("xatlas",),
)
