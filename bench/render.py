"""Benchmark the render stage against issue 7's targets (prints figures and ratios).

Targets (2-core machine, Mesa llvmpipe):
  512x512 frames, 512x512 textures, 15 visemes: blend + render >= 100 frames/s,
                                                render stage incl. PNG >= 50 frames/s
  1920x1080 frames, 2048x2048 textures:          >= 20 frames/s

The mesh is the built-in generic face template (stages/generic_face.py: ~5.9k vertices, 11.5k
triangles, teeth, tongue, cavity) with a planar atlas and 15 jaw openings; textures are smooth
seeded patterns (realistic for PNG compression). Weights ease between visemes like timeline's.

    .venv/bin/python bench/render.py [--frames 120] [--quick]
"""
from __future__ import annotations

import importlib

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline import StageContext  # noqa: E402
from stages import gl  # noqa: E402
render = importlib.import_module("stages.render")  # stages.render is the STAGE object  # noqa: E402
from stages.generic_face import generic_face  # noqa: E402
from stages.visemes import INVENTORIES  # noqa: E402
from tests import synthetic_face as sf  # noqa: E402

VISEMES = INVENTORIES["mpeg4"]


def scene_data(texture_px: int, seed: int = 0) -> dict:
    g = generic_face()
    rng = np.random.default_rng(seed)
    base = g["vertices"].astype(np.float32) + np.array([0, 0, -0.5], np.float32)
    jaw = np.clip((-0.02 - base[:, 1]) / 0.05, 0, 1).astype(np.float32)   # below the lips
    verts = np.stack([base + np.outer(jaw, [0, -0.012 * rng.random(), 0.0]).astype(np.float32)
                      for _ in VISEMES])
    uv = ((base[:, :2] - base[:, :2].min(0)) / np.ptp(base[:, :2], 0)).astype(np.float32)
    y, x = np.mgrid[0:texture_px, 0:texture_px] / texture_px
    textures = []
    for v in range(len(VISEMES)):
        f = 6 + v
        tex = np.stack([0.45 + 0.1 * np.sin(f * 6 * x) * np.cos(f * 4 * y),
                        0.30 + 0.05 * np.sin(f * 5 * y), 0.22 + 0.03 * np.cos(f * 7 * x)], -1)
        textures.append(tex.astype(np.float32))
    return {"vertices": verts, "faces": g["faces"], "part": g["part"], "uv": uv,
            "faces_uv": g["faces"], "vertex_of_uv": np.arange(len(uv), dtype=np.int32),
            "textures": np.asarray(textures)}


def blend_render_fps(data: dict, size: tuple[int, int], n_frames: int, **params) -> float:
    p = render.Params(**params)
    cam = render.framing_camera(data["vertices"].reshape(-1, 3).astype(np.float64),
                                np.tile(data["part"], len(VISEMES)), size, p.fov_y_deg, p.margin)
    scene = render.make_scene(data["vertices"], data["uv"], data["faces_uv"], data["vertex_of_uv"],
                              render.prepare_textures(list(data["textures"]), p.texture_format),
                              cam, size, p)
    weights = sf.sine_weights(n_frames, len(VISEMES))
    render.render_chunk({"scene": scene, "weights": weights[:2]})      # context + upload
    t = time.perf_counter()
    render.render_chunk({"scene": scene, "weights": weights})
    return n_frames / (time.perf_counter() - t)


def stage_fps(data: dict, size: tuple[int, int], n_frames: int) -> float:
    with tempfile.TemporaryDirectory(prefix="visemesh-bench-") as tmp:
        inputs = sf.write_inputs(data, Path(tmp) / "in", VISEMES, sf.sine_weights(n_frames, len(VISEMES)))
        ctx = StageContext.for_test(render.STAGE, Path(tmp) / "out", inputs=inputs,
                                    settings={"render.fps": 30, "render.size": size},
                                    items={"visemes": VISEMES})
        gl.context()                                  # the engine's workers keep theirs warm
        t = time.perf_counter()
        render.run(ctx, render.Params())
        return n_frames / (time.perf_counter() - t)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--quick", action="store_true", help="skip the 1080p / 2048 case")
    args = ap.parse_args(argv)
    n = args.frames
    print(f"renderer: {gl.renderer_name()}")
    d512 = scene_data(512)
    print(f"mesh: {d512['vertices'].shape[1]} vertices, {len(d512['faces'])} triangles, "
          f"{len(VISEMES)} visemes")
    rows = []
    for label, kw in (("msaa 4 (default)", {}), ("msaa off", {"samples": 0})):
        fps = blend_render_fps(d512, (512, 512), n, **kw)
        rows.append((f"512x512 blend+render, {label}", fps, 100.0))
    rows.append(("512x512 render stage incl. PNG + input reading", stage_fps(d512, (512, 512), n), 50.0))
    if not args.quick:
        d2k = scene_data(2048)
        for label, kw in (("msaa 4 (default)", {}), ("msaa off", {"samples": 0})):
            fps = blend_render_fps(d2k, (1920, 1080), max(n // 2, 10), **kw)
            rows.append((f"1920x1080, 2048 textures, blend+render, {label}", fps, 20.0))
    for label, fps, target in rows:
        print(f"{label:58s} {fps:7.1f} frames/s  target {target:5.0f}  ratio {fps / target:5.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
