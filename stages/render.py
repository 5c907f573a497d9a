"""Render: blend the viseme meshes and their textures per frame and rasterise the talking face.

Inputs:  fitted    {viseme: fitted.npz}, template topology, metres, scanner frame
         textures  {viseme: texture.exr}, linear Rec.709, square, all in the shared atlas
         atlas     atlas.npz: uv, faces_uv, vertex_of_uv
         weights   weights.npy, (n_frames, n_visemes) float32, columns in the visemes' order
Settings: render.fps, render.size ([width, height] pixels)
Outputs: frames    frames/frame_00000.png ... (sRGB, 8-bit RGB), or .exr (linear) on request
         report    render.json: frame count, size, camera and its depth range, blend space,
                   renderer

Method (the paper's core, docs/method.md step 5): frame i has weights w_v (rows sum to 1). Its
vertices are sum_v w_v * fitted_v, every vertex, mouth interior included (fit places teeth,
tongue and cavity per viseme, so they follow the blended jaw and lips), and its texture is
sum_v w_v * texture_v texel by texel, in linear light (``blend_space = "encoded"`` blends the
sRGB-encoded values instead, the paper's plain RGB blend, for comparison). The texture blend
happens in a fragment shader that samples only the K visemes active in the frame; sRGB-stored
textures are decoded to linear by the sampler before filtering, so blending stays in linear
light. The mesh is rasterised unlit (the texture is the photographed, light-controlled skin)
through a perspective camera framing the neutral face, with multisampling into an sRGB
framebuffer whose resolve averages in linear light. Frames are independent: they are rendered
in chunks through ``ctx.map``; each worker thread keeps its own EGL context and its uploaded
scene (visemesh/rendering/gl.py), and a frame's bytes do not depend on the chunking or the
scheduler. The blend is visemesh/rendering/blend.py, the camera camera.py, the GPU scene
scene.py, the frames' encoding frames.py.

Speed (bench/render.py): GL state is set once per chunk, readback is pipelined (frame i - 1 is
read while frame i renders), and PNGs are compressed on a pool of threads (OpenImageIO releases
the GIL) with zlib level 1 and the "up" filter while the next frames render. On Mesa's llvmpipe
one process rasterises on about one core and moderngl holds the GIL, so GL work scales with
worker processes (a process scheduler), not threads.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline import InputError, Stage, StageContext
from visemesh.artefacts import read_atlas, read_fitted, read_texture, read_weights
from visemesh.formats import write_json
from visemesh.geometry.head_frame import head_frame
from visemesh.rendering.frames import render_encode_chunk
from visemesh.rendering.framing import framing_camera
from visemesh.rendering.scene import Params, make_scene, prepare_textures

VERSION = 6  # bump when the same inputs and params would give other bytes

CHUNK_FRAMES = 32  # fewest frames per ctx.map task: enough to amortise the scene upload


def _per_viseme(ctx: StageContext, name: str, visemes: tuple[str, ...], what: str) -> list[Path]:
    given = ctx.input(name) or {}
    missing = [
        v for v in visemes if v not in given or given[v] is None or not Path(given[v]).exists()
    ]
    if missing:
        raise InputError(
            f"render: no {what} for viseme(s) {missing}; run the stage that makes "
            f"them (or capture those visemes)"
        )
    extra = sorted(set(given) - set(visemes))
    if extra:
        raise InputError(
            f"render: {what} for visemes {extra} that are not in the session's "
            f"inventory {list(visemes)}"
        )
    return [Path(given[v]) for v in visemes]


def run(ctx: StageContext, params: Params) -> None:
    visemes = tuple(ctx.items("visemes"))
    fitted = [read_fitted(p) for p in _per_viseme(ctx, "fitted", visemes, "fitted mesh")]
    texture_paths = _per_viseme(ctx, "textures", visemes, "texture")
    textures = [read_texture(p) for p in texture_paths]
    for p, tex in zip(texture_paths, textures):
        if tex.shape != textures[0].shape:
            raise InputError(
                f"{p}: texture {tex.shape[1]}x{tex.shape[0]} differs from "
                f"{visemes[0]}'s {textures[0].shape[1]}x{textures[0].shape[0]}; "
                f"bake every viseme at one texture_px"
            )
    n = len(fitted[0].vertices)
    for v, f in zip(visemes, fitted):
        if len(f.vertices) != n or not np.array_equal(f.faces, fitted[0].faces):
            raise InputError(
                f"fit[{v}]: topology differs from fit[{visemes[0]}] "
                f"({len(f.vertices)} vs {n} vertices); every viseme must be fitted "
                f"to one template"
            )
    atlas_path = Path(ctx.input("atlas"))
    atlas = read_atlas(atlas_path)
    if len(atlas.faces_uv) != len(fitted[0].faces) or atlas.vertex_of_uv.max(initial=0) >= n:
        raise InputError(
            f"{atlas_path}: atlas ({len(atlas.faces_uv)} faces) does not match the "
            f"fitted mesh ({len(fitted[0].faces)} faces, {n} vertices); "
            f"re-run uv_atlas"
        )
    weights = read_weights(Path(ctx.input("weights")), visemes)

    width, height = (int(s) for s in ctx.setting("render.size"))
    # Frame every viseme's skin at once, so the camera does not depend on which one is neutral.
    camera = framing_camera(
        np.concatenate([f.vertices for f in fitted]).astype(np.float64),
        np.tile(fitted[0].part, len(fitted)),
        (width, height),
        params.fov_y_deg,
        params.margin,
        head_frame(fitted[0].vertices, fitted[0].landmarks),
    )
    scene = make_scene(
        np.stack([f.vertices for f in fitted]),
        atlas.uv,
        atlas.faces_uv,
        atlas.vertex_of_uv,
        prepare_textures(textures, params.texture_format),
        camera,
        (width, height),
        params,
    )
    # One chunk per worker when there are many frames: every chunk carries the whole scene
    # (all textures) to its worker, which costs as much as rendering at 2048 px textures.
    per_chunk = max(CHUNK_FRAMES, -(-len(weights) // max(ctx.workers, 1)))
    work = [
        {"scene": scene, "weights": weights[i : i + per_chunk]}
        for i in range(0, len(weights), per_chunk)
    ]
    out = ctx.output("frames")
    ext = params.frame_format
    i, renderer = 0, "none (no frames)"
    for chunk in ctx.map(render_encode_chunk, work):
        renderer = chunk["renderer"]
        for data in chunk["frames"]:
            (out / f"frame_{i:05d}.{ext}").write_bytes(data)
            i += 1
    ctx.log.info("rendered %d frames at %dx%d", i, width, height)
    write_json(
        ctx.output("report"),
        {
            "frames": i,
            "fps": ctx.setting("render.fps"),
            "size": [width, height],
            "frame_format": ext,
            "visemes": list(visemes),
            "blend_space": params.blend_space,
            "texture_format": params.texture_format,
            "background_srgb": params.background_srgb,
            "camera": camera,
            "depth_range_m": list(scene["depth_range_m"]),
            "renderer": renderer,
        },
    )


STAGE = Stage(
    name="render",
    version=VERSION,
    params=Params,
    inputs={
        "fitted": "fit.fitted",
        "textures": "texture.texture",
        "atlas": "uv_atlas.atlas",
        "weights": "timeline.weights",
    },
    outputs={"frames": "frames/", "report": "render.json"},
    settings=("render.fps", "render.size"),
    publish={"frames": "frames/"},
    tools=("moderngl", "OpenImageIO"),
    run=run,
)
