"""Benchmark the render stage against issue 7's targets (prints figures and ratios).

Targets (2-core machine, Mesa llvmpipe):
  512x512 frames, 512x512 textures, 15 visemes: blend + render >= 100 frames/s,
                                                render stage incl. PNG >= 50 frames/s
  1920x1080 frames, 2048x2048 textures:          >= 20 frames/s

The mesh is the generic face template (visemesh/registration/generic_face.py: ~5.9k vertices, 11.5k
triangles, teeth, tongue, cavity) with a planar atlas and 15 jaw openings; textures are smooth
seeded patterns (realistic for PNG compression). Weights ease between visemes like timeline's.

Because the machine is shared, every figure is printed beside a plain-moderngl baseline measured
right before it at the same size (a grid of ~5.8k vertices / 11k triangles, flat colour: write
the VBO, clear, draw, read back, every frame): what llvmpipe itself allows there and then.
Findings behind the stage's choices (llvmpipe, Mesa 22.3): one process renders on about one
core whatever LP_NUM_THREADS says, and moderngl holds the GIL, so GL threads in one process do
not add up while processes do (the "2 processes" rows: ctx.map on a process scheduler such as
``--scheduler local-cluster``); llvmpipe rounds 2 samples up to 4 (same bytes, same time), so
multisampling is 4 or off; against a 64-sample reference, frames without multisampling reach
~35.6 dB PSNR, 4x ~47.4 dB (0.46 % vs 0.23 % of pixels off by more than 8 levels, silhouettes).

    .venv/bin/python bench/render.py [--frames 120] [--quick]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline import StageContext  # noqa: E402
from stages import render  # noqa: E402
from tests import synthetic_face as sf  # noqa: E402
from visemesh.registration.generic_face import generic_face  # noqa: E402
from visemesh.rendering import gl  # noqa: E402
from visemesh.rendering.frames import encode_frame, render_encode_chunk  # noqa: E402
from visemesh.rendering.framing import framing_camera  # noqa: E402
from visemesh.rendering.scene import make_scene as scene_of  # noqa: E402
from visemesh.rendering.scene import prepare_textures, render_chunk  # noqa: E402
from visemesh.speech.visemes import INVENTORIES  # noqa: E402

VISEMES = INVENTORIES["mpeg4"]


def scene_data(texture_px: int, seed: int = 0) -> dict:
    g = generic_face()
    rng = np.random.default_rng(seed)
    base = g["vertices"].astype(np.float32) + np.array([0, 0, -0.5], np.float32)
    jaw = np.clip((-0.02 - base[:, 1]) / 0.05, 0, 1).astype(np.float32)  # below the lips
    verts = np.stack(
        [base + np.outer(jaw, [0, -0.012 * rng.random(), 0.0]).astype(np.float32) for _ in VISEMES]
    )
    uv = ((base[:, :2] - base[:, :2].min(0)) / np.ptp(base[:, :2], 0)).astype(np.float32)
    y, x = np.mgrid[0:texture_px, 0:texture_px] / texture_px
    textures = []
    for v in range(len(VISEMES)):
        f = 6 + v
        tex = np.stack(
            [
                0.45 + 0.1 * np.sin(f * 6 * x) * np.cos(f * 4 * y),
                0.30 + 0.05 * np.sin(f * 5 * y),
                0.22 + 0.03 * np.cos(f * 7 * x),
            ],
            -1,
        )
        textures.append(tex.astype(np.float32))
    return {
        "vertices": verts,
        "faces": g["faces"],
        "part": g["part"],
        "uv": uv,
        "faces_uv": g["faces"],
        "vertex_of_uv": np.arange(len(uv), dtype=np.int32),
        "textures": np.asarray(textures),
    }


BASELINE_VS = """
#version 410 core
in vec3 in_pos;
void main() { gl_Position = vec4(in_pos, 1.0); }
"""
BASELINE_FS = """
#version 410 core
out vec4 colour;
void main() { colour = vec4(0.6, 0.4, 0.3, 1.0); }
"""


def baseline_fps(size: tuple[int, int], n_frames: int, samples: int = 0) -> float:
    """Plain moderngl: a 77x77 grid (5.9k vertices, 11.5k triangles) covering the frame, flat
    colour; per frame write the VBO, clear, draw, (resolve,) read back. llvmpipe's ceiling."""
    ctx = gl.context()
    g = 77
    s = np.linspace(-0.9, 0.9, g, dtype=np.float32)
    gx, gy = np.meshgrid(s, s)
    verts = np.stack([gx, gy, np.zeros_like(gx)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(g - 1), np.arange(g - 1))
    a = (j * g + i).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + g + 1], 1), np.stack([a, a + g + 1, a + g], 1)])
    prog = ctx.program(vertex_shader=BASELINE_VS, fragment_shader=BASELINE_FS)
    vbo = ctx.buffer(reserve=verts.nbytes, dynamic=True)
    ibo = ctx.buffer(faces.astype("i4"))
    vao = ctx.vertex_array(prog, [(vbo, "3f", "in_pos")], index_buffer=ibo, index_element_size=4)
    fbo = ctx.simple_framebuffer(size)
    fbo_ms = ctx.simple_framebuffer(size, samples=samples) if samples else fbo
    ctx.enable(ctx.DEPTH_TEST)

    def frame(k: int) -> None:
        vbo.write(verts * (1 + 0.001 * (k % 7)))
        fbo_ms.use()
        fbo_ms.clear(0.0, 0.0, 0.0, 1.0, depth=1.0)
        vao.render()
        if samples:
            ctx.copy_framebuffer(fbo, fbo_ms)
        fbo.read(components=3, alignment=1)

    frame(0)
    t = time.perf_counter()
    for k in range(n_frames):
        frame(k)
    fps = n_frames / (time.perf_counter() - t)
    for obj in (vao, prog, vbo, ibo, fbo, *(() if fbo_ms is fbo else (fbo_ms,))):
        obj.release()
    return fps


def make_scene(data: dict, size: tuple[int, int], **params) -> dict:
    p = render.Params(**params)
    cam = framing_camera(
        data["vertices"].reshape(-1, 3).astype(np.float64),
        np.tile(data["part"], len(VISEMES)),
        size,
        p.fov_y_deg,
        p.margin,
    )
    return scene_of(
        data["vertices"],
        data["uv"],
        data["faces_uv"],
        data["vertex_of_uv"],
        prepare_textures(list(data["textures"]), p.texture_format),
        cam,
        size,
        p,
    )


def blend_render_fps(data: dict, size: tuple[int, int], n_frames: int, **params) -> float:
    scene = make_scene(data, size, **params)
    weights = sf.sine_weights(n_frames, len(VISEMES))
    render_chunk({"scene": scene, "weights": weights[:2]})  # context + upload
    t = time.perf_counter()
    render_chunk({"scene": scene, "weights": weights})
    return n_frames / (time.perf_counter() - t)


def chunk_digest(work: dict) -> str:
    """render_chunk in a worker process, returning a digest (no frame transfer)."""
    import hashlib

    h = hashlib.blake2b(digest_size=8)
    for f in render_chunk(work):
        h.update(f.tobytes())
    return h.hexdigest()


def process_fps(
    data: dict, size: tuple[int, int], n_frames: int, func, procs: int = 2, **params
) -> float:
    """Frames/s with ``procs`` worker processes mapping ``func`` over one chunk per process,
    scene shipped with every chunk (as ctx.map on a process scheduler does)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    scene = make_scene(data, size, **params)
    weights = sf.sine_weights(n_frames, len(VISEMES))
    step = -(-n_frames // procs)
    work = [{"scene": scene, "weights": weights[i : i + step]} for i in range(0, n_frames, step)]
    warm = [{"scene": scene, "weights": weights[:1]}] * procs
    with ProcessPoolExecutor(procs, mp_context=multiprocessing.get_context("spawn")) as pool:
        list(pool.map(func, warm))  # contexts + uploads (a long-lived worker keeps them)
        t = time.perf_counter()
        list(pool.map(func, work))
        return n_frames / (time.perf_counter() - t)


def png_fps(data: dict, size: tuple[int, int], n_frames: int, threads: int) -> float:
    """PNG encoding alone (`encode_frame`) on ``threads`` threads."""
    from concurrent.futures import ThreadPoolExecutor

    frames = render_chunk(
        {
            "scene": make_scene(data, size),
            "weights": sf.sine_weights(min(n_frames, 16), len(VISEMES)),
        }
    )
    frames = [frames[k % len(frames)] for k in range(n_frames)]
    with ThreadPoolExecutor(threads) as pool:
        t = time.perf_counter()
        list(pool.map(lambda f: encode_frame(f, "png"), frames))
        return n_frames / (time.perf_counter() - t)


def stage_fps(data: dict, size: tuple[int, int], n_frames: int) -> float:
    with tempfile.TemporaryDirectory(prefix="visemesh-bench-") as tmp:
        inputs = sf.write_inputs(
            data, Path(tmp) / "in", VISEMES, sf.sine_weights(n_frames, len(VISEMES))
        )
        ctx = StageContext.for_test(
            render.STAGE,
            Path(tmp) / "out",
            inputs=inputs,
            settings={"render.fps": 30, "render.size": size},
            items={"visemes": VISEMES},
        )
        gl.context()  # the engine's workers keep theirs warm
        t = time.perf_counter()
        render.run(ctx, render.Params())
        return n_frames / (time.perf_counter() - t)


def main(argv: list[str] | None = None) -> int:
    import os

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--quick", action="store_true", help="skip the 1080p / 2048 case")
    args = ap.parse_args(argv)
    n = args.frames
    print(f"renderer: {gl.renderer_name()}, {os.cpu_count()} CPUs")
    d512 = scene_data(512)
    print(
        f"mesh: {d512['vertices'].shape[1]} vertices, {len(d512['faces'])} triangles, "
        f"{len(VISEMES)} visemes"
    )
    rows = []  # label, fps, target, plain-moderngl baseline fps (or None)

    def row(label, figure, target, size=None, samples=0, base_n=None):
        """Measure ``figure()``; the shared machine's baseline brackets it (before, after)."""
        before = baseline_fps(size, base_n or n, samples) if size else None
        fps = figure()
        base = (before + baseline_fps(size, base_n or n, samples)) / 2 if size else None
        rows.append((label, fps, target, base))

    s512, cpus = (512, 512), os.cpu_count() or 2
    row(
        "512 blend+render, msaa 4 (default)",
        lambda: blend_render_fps(d512, s512, n),
        100.0,
        s512,
        4,
    )
    row(
        "512 blend+render, msaa off",
        lambda: blend_render_fps(d512, s512, n, samples=0),
        100.0,
        s512,
        0,
    )
    row(
        "512 blend+render, msaa 4, 2 processes",
        lambda: process_fps(d512, s512, n, chunk_digest),
        100.0,
        s512,
        4,
    )
    row(
        "512 blend+render, msaa off, 2 processes",
        lambda: process_fps(d512, s512, n, chunk_digest, samples=0),
        100.0,
        s512,
        0,
    )
    row("512 PNG encoding alone, 1 thread", lambda: png_fps(d512, s512, n, 1), None)
    row(f"512 PNG encoding alone, {cpus} threads", lambda: png_fps(d512, s512, n, cpus), None)
    row(
        "512 render stage incl. PNG + input reading",
        lambda: stage_fps(d512, s512, n),
        50.0,
        s512,
        4,
    )
    row(
        "512 render+PNG (render_encode_chunk), 2 processes",
        lambda: process_fps(d512, s512, n, render_encode_chunk),
        50.0,
        s512,
        4,
    )
    if not args.quick:
        d2k = scene_data(2048)
        hd, m = (1920, 1080), max(n // 2, 10)
        row(
            "1080p, 2048 tex, blend+render, msaa 4 (default)",
            lambda: blend_render_fps(d2k, hd, m),
            20.0,
            hd,
            4,
            m,
        )
        row(
            "1080p, 2048 tex, blend+render, msaa off",
            lambda: blend_render_fps(d2k, hd, m, samples=0),
            20.0,
            hd,
            0,
            m,
        )
        row(
            "1080p, 2048 tex, blend+render, msaa 4, 2 processes",
            lambda: process_fps(d2k, hd, m, chunk_digest),
            20.0,
            hd,
            4,
            m,
        )
    print(
        f"{'':52s} {'frames/s':>9s} {'target':>7s} {'ratio':>6s} {'plain GL':>9s} {'of plain':>8s}"
    )
    for label, fps, target, base in rows:
        t = f"{target:7.0f} {fps / target:6.2f}" if target else f"{'-':>7s} {'-':>6s}"
        b = f"{base:9.1f} {fps / base:8.2f}" if base else f"{'-':>9s} {'-':>8s}"
        print(f"{label:52s} {fps:9.1f} {t} {b}")
    print(
        "plain GL: the plain-moderngl baseline (flat grid, same size and samples, one "
        "process), mean of runs just before and after the figure; 'of plain' = frames/s / plain GL"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
