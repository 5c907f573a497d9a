"""Player: a page that plays the talking face in a browser, with the session's report.

Inputs:  animation   animation.glb (export): meshes, morph targets, weights, every texture
         render      render.json (render): its camera and depth range, frame size and background
         audio       session [speech] audio: anything PyAV decodes
         fit_reports {viseme: fit.json} (fit[v]); colour_reports {viseme: colour.json}
Settings: render.fps, session.name (the page's title)
Outputs: page        index.html, the page (published as out/<session>/index.html)
         script      player.js, its code
         data        player_data.js: what it shows (visemesh/rendering/player.py)

Method: the page does in WebGL2 what the render stage does with OpenGL (docs/method.md step
5): at the audio's current time, the glb's weights (linear between the frames' samples)
blend its morph targets on the CPU and its visemes' textures per pixel in linear light,
through the render stage's own camera matrix, so the page at t = i / fps shows frame i. The
scrubber is the speech's waveform with the dominant viseme of each frame under it; the report
is the contact sheet, each viseme's fit figures and error map, its colour figures (images by
their published paths beside the page) and the render's record. Nothing is fetched: the page
opens from disk with no network.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import InputError, Stage, StageContext
from visemesh.rendering.framing import camera_matrices
from visemesh.rendering.player import page_file, player_data, wav_bytes, waveform
from visemesh.speech.audio import read_audio
from visemesh.texture.images import srgb_decode

VERSION = 4  # bump when the same inputs and params would give other bytes


@dataclass(frozen=True)
class Params:
    pass


def _json(path: Path | None) -> dict:
    if path is None:
        return {}
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read ({exc}); re-run the stage that wrote it") from None


def fit_figures(report: dict, viseme: str) -> dict:
    """The fit figures the page lists for one viseme."""
    errors = report.get("errors", {})
    sources: dict[str, int] = {}
    for entry in (report.get("landmarks") or {}).values():
        sources[entry["source"]] = sources.get(entry["source"], 0) + 1
    return {
        "face_mean_mm": (errors.get("face") or {}).get("mean_mm"),
        "face_p95_mm": (errors.get("face") or {}).get("p95_mm"),
        "lips_p95_mm": (errors.get("lips") or {}).get("p95_mm"),
        "landmarks": ", ".join(f"{n} {s}" for s, n in sorted(sources.items())),
        "error_map": f"reports/fit_error_{viseme}.png",
    }


def run(ctx: StageContext, params: Params) -> None:
    visemes = tuple(ctx.items("visemes"))
    render = _json(ctx.input("render"))
    projection, view = camera_matrices(render["camera"], *render["depth_range_m"])
    samples, rate = read_audio(Path(ctx.input("audio")))
    fit_reports, colour_reports = ctx.input("fit_reports") or {}, ctx.input("colour_reports") or {}
    report = {
        "visemes": list(visemes),
        "contact_sheet": "contact_sheet.png",
        "fit": {v: fit_figures(_json(fit_reports.get(v)), v) for v in visemes},
        "colour": {
            v: {
                "before": (c.get("de2000_before") or {}).get("mean"),
                "after": (c.get("de2000_after") or {}).get("mean"),
            }
            for v in visemes
            for c in [_json(colour_reports.get(v))]
        },
        "run": {k: render.get(k) for k in ("frames", "fps", "size", "blend_space", "renderer")},
    }
    data = player_data(
        str(ctx.setting("session.name") or "session"),
        Path(ctx.input("animation")).read_bytes(),
        wav_bytes(samples, rate),
        len(samples) / rate,
        float(ctx.setting("render.fps")),
        tuple(render["size"]),
        projection,
        view,
        float(srgb_decode(np.float64(render.get("background_srgb", 0.0)))),
        waveform(samples),
        report,
    )
    ctx.output("data").write_text(data, encoding="utf-8")
    ctx.output("page").write_bytes(page_file("index.html"))
    ctx.output("script").write_bytes(page_file("player.js"))
    ctx.log.info("player page: %.1f MB of data", len(data) / 1e6)


STAGE = Stage(
    name="player",
    version=VERSION,
    params=Params,
    inputs={
        "animation": "export.animation",
        "render": "render.report",
        "audio": "session:speech.audio",
        "fit_reports": "fit.report",
        "colour_reports": "colour.report",
    },
    outputs={"page": "index.html", "script": "player.js", "data": "player_data.js"},
    settings=("render.fps", "session.name"),
    publish={"page": "index.html", "script": "player.js", "data": "player_data.js"},
    run=run,
)
