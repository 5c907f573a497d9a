"""Template: the generic face mesh every viseme is fitted with (the paper's generic wireframe).

Inputs:  mesh       session [template] mesh: "builtin:generic-face"
                    (visemesh/registration/generic_face.py) or an OBJ/PLY triangle mesh in
                    metres, face looking toward +z, +y up
         landmarks  session [template] landmarks: for a user mesh, a JSON
                    {"scheme": "ibug68", "points": {"48": vertex_index, ...}} (vertex indices)
Outputs: template   template.npz: vertices (n, 3) float64 metres, faces (m, 3) int32, part (n,)
                    uint8 (skin 0, upper_teeth 1, lower_teeth 2, tongue 3, cavity 4), landmarks
                    (68,) int32 vertex per iBUG-68 point (-1 where none), mouth_loop (k,) int32
                    (the inner-lip loop; empty for a template without one)
         report     template.json: counts per part, which landmarks exist, where it came from

A user template is validated: every landmark the fit needs (eyes, brows, nose, lips, chin), no
edge shared by more than two triangles, and a lip opening (a boundary loop through the inner-lip
landmarks 62 and 66), each a one-line InputError naming the file and the fix
(visemesh/registration/template.py). `check` runs that validation before anything runs.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import Stage, StageContext
from visemesh.artefacts import write_template
from visemesh.formats import write_json
from visemesh.params_check import check_params
from visemesh.registration.generic_face import PART_NAMES, generic_face
from visemesh.registration.template import BUILTIN, load_user_template, template_path

VERSION = 6  # bump when the same inputs and params would give other bytes


@dataclass(frozen=True)
class Params:
    h_fine_mm: float = 1.25  # grid step of the built-in face around the mouth
    h_coarse_mm: float = 4.0  # and far from it

    def __post_init__(self) -> None:
        check_params(self, positive=("h_fine_mm", "h_coarse_mm"))


def check(
    inputs: Mapping[str, Path | str | None], setting: Callable[[str], Any], params: Params
) -> None:
    """Before anything runs: refuse an unknown built-in, and a user template (mesh and
    landmarks) that `load_user_template` would refuse; a face template reads and validates
    in well under 0.1 s."""
    mesh = template_path(inputs.get("mesh"))
    if mesh is not None:
        load_user_template(mesh, inputs.get("landmarks"))


def run(ctx: StageContext, params: Params) -> None:
    mesh = template_path(ctx.input("mesh"))
    if mesh is None:
        tmpl = generic_face(params.h_fine_mm, params.h_coarse_mm)
        source = BUILTIN
    else:
        tmpl = load_user_template(mesh, ctx.input("landmarks"))
        source = mesh.name
    write_template(ctx.output("template"), tmpl)
    counts = np.bincount(tmpl["part"], minlength=5)
    write_json(
        ctx.output("report"),
        {
            "source": source,
            "vertices": int(len(tmpl["vertices"])),
            "triangles": int(len(tmpl["faces"])),
            "parts": {PART_NAMES[i]: int(counts[i]) for i in range(5)},
            "landmarks": [int(i) for i in np.where(tmpl["landmarks"] >= 0)[0]],
            "mouth_loop_vertices": int(len(tmpl["mouth_loop"])),
        },
    )
    ctx.log.info("%s: %d vertices, %d triangles", source, len(tmpl["vertices"]), len(tmpl["faces"]))


STAGE = Stage(
    name="template",
    version=VERSION,
    params=Params,
    run=run,
    inputs={"mesh": "session:template.mesh", "landmarks": "session:template.landmarks"},
    outputs={"template": "template.npz", "report": "template.json"},
    check=check,
    uses=lambda setting: (
        ("mesh",) if str(setting("template.mesh")).startswith("builtin:") else ("mesh", "landmarks")
    ),
)
