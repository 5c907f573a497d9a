"""Render: blend the viseme meshes and their textures per frame and rasterise the talking face.

Inputs:  fitted    {viseme: fitted.npz}, template topology, metres, scanner frame
         textures  {viseme: texture.exr}, linear Rec.709, square, all in the shared atlas
         atlas     atlas.npz: uv, faces_uv, vertex_of_uv
         weights   weights.npy, (n_frames, n_visemes) float32, columns in the visemes' order
Settings: render.fps, render.size ([width, height] pixels)
Outputs: frames    frames/frame_00000.png ... (sRGB, 8-bit RGB), or .exr (linear) on request
         report    render.json: frame count, size, camera, blend space, renderer

Method (the paper's core, PAPER.md step 5): frame i has weights w_v (rows sum to 1). Its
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
scene (stages/gl.py), and a frame's bytes do not depend on the chunking or the scheduler.

Speed (bench/render.py): GL state is set once per chunk, readback is pipelined (frame i - 1 is
read while frame i renders), and PNGs are compressed on a pool of threads (OpenImageIO releases
the GIL) with zlib level 1 and the "up" filter while the next frames render. On Mesa's llvmpipe
one process rasterises on about one core and moderngl holds the GIL, so GL work scales with
worker processes (a process scheduler), not threads.
"""
from __future__ import annotations

import hashlib
import math
import os
import tempfile
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import InputError, Stage, StageContext

from visemesh.rendering import gl
from visemesh.formats import Faces, Image, Points, UV, write_json
from visemesh.texture.images import read_exr, srgb_decode, srgb_encode, write_image
from stages.meshes import head_frame
from stages.params_check import check_params

VERSION = 4                # 4: a head not in the convention's frame filmed in its own;
#                            2: PNG frames written with the "up" filter (other bytes);
#                            3: EXR frames without a time stamp (they differed run to run)

MAX_ACTIVE = 16            # textures one frame may blend (sampler units in the shader)
WEIGHT_EPS = 1e-6          # weights below this are treated as 0 (timeline rounding)
CHUNK_FRAMES = 32          # fewest frames per ctx.map task: enough to amortise the scene upload
GL_SRGB8_ALPHA8 = 0x8C43
GL_FRAMEBUFFER_SRGB = 0x8DB9
PNG_FILTER_UP = 0x20          # libpng's PNG_FILTER_UP, OIIO's "png:filter"
ENCODE_THREADS = 0            # frame-encoding threads per process; 0 = one per CPU
BLEND_SPACES = ("linear", "encoded")
TEXTURE_FORMATS = ("srgb8", "float16")
FRAME_FORMATS = ("png", "exr")


@dataclass(frozen=True)
class Params:
    fov_y_deg: float = 20.0          # vertical field of view of the framing camera
    margin: float = 1.15             # frame height / face height
    samples: int = 4                 # multisampling; 0 or 1 = off
    blend_space: str = "linear"      # linear | encoded (the paper's plain RGB blend)
    texture_format: str = "srgb8"    # srgb8 (fast, 8-bit sRGB) | float16 (HDR, exact)
    frame_format: str = "png"        # png (sRGB 8-bit) | exr (linear half float)
    background_srgb: float = 0.0     # grey level of the background, sRGB in [0, 1]

    def __post_init__(self) -> None:
        check_params(self, non_negative=("samples",), positive=("margin",),
                     fractions=("background_srgb",), ranges={"fov_y_deg": (1, 179)},
                     choices={"blend_space": BLEND_SPACES, "texture_format": TEXTURE_FORMATS,
                              "frame_format": FRAME_FORMATS})


# -- blending ---------------------------------------------------------------------------------

def active_visemes(weights: np.ndarray, max_active: int = MAX_ACTIVE) -> tuple[np.ndarray, np.ndarray]:
    """The visemes a frame blends: indices (ascending) and their weights, renormalised to 1.

    weights : (n_visemes,) non-negative, summing to 1.  Weights below `WEIGHT_EPS` are dropped;
    beyond ``max_active`` only the largest are kept (ties: lower index first).
    Returns (k,) int32 indices and (k,) float32 weights.
    """
    w = np.asarray(weights, dtype=np.float64)
    idx = np.flatnonzero(w > WEIGHT_EPS)
    if len(idx) > max_active:
        order = np.lexsort((idx, -w[idx]))      # by weight descending, then index
        idx = np.sort(idx[order[:max_active]])
    if len(idx) == 0:
        raise InputError("a frame has no positive weight; timeline rows must sum to 1")
    kept = w[idx] / w[idx].sum()
    return idx.astype(np.int32), kept.astype(np.float32)


def blend_vertices(vertices: np.ndarray, indices: np.ndarray, weights: np.ndarray) -> Points:
    """sum_k weights[k] * vertices[indices[k]].

    vertices : (n_visemes, n, 3) float32, metres.  indices, weights : (k,) from `active_visemes`.
    Returns (n, 3) float32.  Accumulates in float64 so the result does not depend on k's order.
    """
    out = np.zeros(vertices.shape[1:], dtype=np.float64)
    for i, w in zip(indices.tolist(), weights.tolist()):
        out += w * vertices[i]
    return out.astype(np.float32)


def blend_textures(textures: np.ndarray, indices: np.ndarray, weights: np.ndarray,
                   blend_space: str = "linear") -> Image:
    """The CPU reference of the shader's texture blend (tests, notebooks).

    textures : (n_visemes, h, w, 3) float32, linear.  Returns (h, w, 3) float32 linear.
    ``blend_space = "encoded"`` blends sRGB-encoded values, then decodes (the paper's blend).
    """
    if blend_space not in BLEND_SPACES:
        raise InputError(f"blend_space {blend_space!r} is unknown; use one of {BLEND_SPACES}")
    out = np.zeros(textures.shape[1:], dtype=np.float64)
    for i, w in zip(indices.tolist(), weights.tolist()):
        out += w * (srgb_encode(textures[i]) if blend_space == "encoded" else textures[i])
    return (srgb_decode(out) if blend_space == "encoded" else out).astype(np.float32)


# -- camera -----------------------------------------------------------------------------------

def framing_camera(vertices: Points, part: np.ndarray | None, size: tuple[int, int],
                   fov_y_deg: float, margin: float, axes: np.ndarray | None = None
                   ) -> dict[str, Any]:
    """A pinhole camera on the scanner's side (+z) looking down -z at the face's skin.

    vertices : (n, 3) metres, the neutral mesh.  part : (n,) uint8 codes (0 = skin) or None.
    size : (width, height) pixels.  axes : (3, 3) rows the head's right, up and forward
    (`head_frame`) for a scan whose frame is not the scanner's convention: the camera is then
    in front of the face along its forward, upright along its up.  Returns a camera dict in
    camera.json's convention (OpenCV intrinsics, x_cam = R @ X + t), without distortion.
    """
    width, height = size
    skin = vertices if part is None or not np.any(part == 0) else vertices[part == 0]
    if axes is not None:
        skin = skin @ np.asarray(axes, np.float64).T      # in the head's frame
    lo, hi = skin.min(axis=0), skin.max(axis=0)
    centre = (lo + hi) / 2
    f = (height / 2) / math.tan(math.radians(fov_y_deg) / 2)
    # Distance at which the face's height (or width, for a narrow frame) fills the frame / margin.
    half = max((hi[1] - lo[1]) / 2, (hi[0] - lo[0]) / 2 * height / width) * margin
    distance = half * f / (height / 2) + (hi[2] - centre[2])
    eye = np.array([centre[0], centre[1], hi[2] + distance - (hi[2] - centre[2])])
    rotation = np.diag([1.0, -1.0, -1.0])       # camera x = X, y down = -Y, forward = -Z
    if axes is not None:
        eye = np.asarray(axes, np.float64).T @ eye
        rotation = rotation @ np.asarray(axes, np.float64)
    translation = -rotation @ eye
    return {"width": int(width), "height": int(height), "fx": f, "fy": f,
            "cx": (width - 1) / 2, "cy": (height - 1) / 2,
            "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "k3": 0.0,
            "rotation": rotation.tolist(), "translation": translation.tolist()}


def camera_mvp(camera: dict[str, Any], near_m: float, far_m: float) -> np.ndarray:
    """The OpenGL clip-from-scanner matrix of an OpenCV camera (camera.json convention).

    Pixel (0, 0) is the centre of the top-left pixel; the rendered image, read top row first,
    lines up with the camera's pixels.  Distortion (k1..k3, p1, p2) is not modelled.
    Returns (4, 4) float64, column vectors (clip = M @ [X, 1]).
    """
    w, h = camera["width"], camera["height"]
    fx, fy, cx, cy = camera["fx"], camera["fy"], camera["cx"], camera["cy"]
    view = np.eye(4)
    # OpenCV camera (y down, z forward) -> GL eye (y up, z backward).
    view[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ np.asarray(camera["rotation"], dtype=np.float64)
    view[:3, 3] = np.diag([1.0, -1.0, -1.0]) @ np.asarray(camera["translation"], dtype=np.float64)
    n, f = near_m, far_m
    proj = np.array([
        [2 * fx / w, 0.0, 1 - 2 * (cx + 0.5) / w, 0.0],
        [0.0, 2 * fy / h, 2 * (cy + 0.5) / h - 1, 0.0],
        [0.0, 0.0, -(f + n) / (f - n), -2 * f * n / (f - n)],
        [0.0, 0.0, -1.0, 0.0]])
    return proj @ view


def depth_range(vertices: np.ndarray, camera: dict[str, Any]) -> tuple[float, float]:
    """Near and far planes (metres) that bracket every viseme's mesh in front of the camera.

    vertices : (n_visemes, n, 3) or (n, 3).
    """
    pts = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    z = pts @ np.asarray(camera["rotation"])[2] + camera["translation"][2]
    lo, hi = float(z.min()), float(z.max())
    pad = max(hi - lo, 1e-3)
    return max(lo - pad, 1e-3, hi * 1e-4), hi + pad


# -- GPU scene ----------------------------------------------------------------------------------

VERTEX_SHADER = """
#version 410 core
uniform mat4 mvp;
in vec3 in_pos;
in vec2 in_uv;
out vec2 v_uv;
void main() {
    v_uv = in_uv;
    gl_Position = mvp * vec4(in_pos, 1.0);
}
"""

FRAGMENT_SHADER = """
#version 410 core
#define K %(k)d
#define ENCODED %(encoded)d
uniform sampler2D tex[K];
uniform float w[K];
in vec2 v_uv;
out vec4 colour;
vec3 encode(vec3 c) {
    c = clamp(c, 0.0, 1.0);
    return mix(12.92 * c, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(0.0031308, c));
}
vec3 decode(vec3 c) {
    return mix(c / 12.92, pow((c + 0.055) / 1.055, vec3(2.4)), step(0.04045, c));
}
void main() {
    vec3 c = vec3(0.0);
    for (int i = 0; i < K; ++i) {
        vec3 s = texture(tex[i], v_uv).rgb;
#if ENCODED
        s = encode(s);
#endif
        c += w[i] * s;
    }
#if ENCODED
    c = decode(c);
#endif
    colour = vec4(c, 1.0);
}
"""


class Scene:
    """One scene's GPU resources in one context: textures, buffers, programs, framebuffers.

    Frames are pipelined: `draw` queues frame i and resolves it into one of two targets, and
    the caller reads frame i - 1 (`read`) while the renderer works on frame i, so readback
    does not stall the queue. GL state that does not change between frames (depth test,
    sRGB writes, the camera) is set once, textures are bound only when a unit changes.
    """

    def __init__(self, ctx: Any, scene: dict[str, Any]) -> None:
        self.ctx = ctx
        self.size = tuple(scene["size"])
        self.exr = scene["frame_format"] == "exr"
        self.encoded = scene["blend_space"] == "encoded"
        self.vertex_of_uv = scene["vertex_of_uv"]
        self.mvp = np.ascontiguousarray(np.asarray(scene["mvp"]).T, dtype="f4")  # column-major
        self.textures = []
        # Mipmaps double the texel fetches; they only pay where a texture is minified enough
        # to alias (a texture well above the frame's height).
        mip = scene["textures"][0].shape[0] > 1.5 * self.size[1] if scene["textures"] else False
        for tex in scene["textures"]:
            if tex.dtype == np.uint8:
                t = ctx.texture(tex.shape[1::-1], 4, np.ascontiguousarray(tex),
                                internal_format=GL_SRGB8_ALPHA8)
            else:
                t = ctx.texture(tex.shape[1::-1], 4, np.ascontiguousarray(tex), dtype="f2")
            if mip:
                t.build_mipmaps()
                t.filter = (ctx.LINEAR_MIPMAP_LINEAR, ctx.LINEAR)
            else:
                t.filter = (ctx.LINEAR, ctx.LINEAR)
            t.repeat_x = t.repeat_y = False
            self.textures.append(t)
        k = len(self.vertex_of_uv)
        self.pos = ctx.buffer(reserve=k * 12, dynamic=True)
        self.uv = ctx.buffer(np.ascontiguousarray(scene["uv"], dtype="f4"))
        self.ibo = ctx.buffer(np.ascontiguousarray(scene["faces_uv"], dtype="i4"))
        self.programs: dict[int, tuple[Any, Any]] = {}
        samples = scene["samples"] if scene["samples"] > 1 else 0
        self._owned = [self.pos, self.uv, self.ibo, *self.textures]

        def colour_target() -> Any:
            if self.exr:
                return ctx.texture(self.size, 4, dtype="f4")
            return ctx.texture(self.size, 4, internal_format=GL_SRGB8_ALPHA8)

        colours = [colour_target(), colour_target()]     # two resolve targets: the pipeline
        if samples:
            # sRGB multisample buffer: the resolve averages samples in linear light.
            if self.exr:
                colour_ms = ctx.renderbuffer(self.size, 4, samples=samples, dtype="f4")
            else:
                colour_ms = ctx.texture(self.size, 4, samples=samples, renderbuffer=True,
                                        internal_format=GL_SRGB8_ALPHA8)
            depth = ctx.depth_renderbuffer(self.size, samples=samples)
            self.fbo_ms = ctx.framebuffer([colour_ms], depth)
            self.targets = [ctx.framebuffer([c]) for c in colours]
            self._owned += [colour_ms, depth, self.fbo_ms]
        else:
            depth = ctx.depth_renderbuffer(self.size)
            self.fbo_ms = None
            self.targets = [ctx.framebuffer([c], depth) for c in colours]
            self._owned += [depth]
        self._owned += [*colours, *self.targets]
        self.bound: list[int] = []        # texture index bound to each unit
        self.drawn = 0                    # frames drawn; frame j sits in targets[j % 2]
        bg = float(srgb_decode(scene["background_srgb"]))
        self.clear = (bg, bg, bg, 1.0)

    def program(self, k: int) -> tuple[Any, Any]:
        if k not in self.programs:
            prog = self.ctx.program(vertex_shader=VERTEX_SHADER,
                                    fragment_shader=FRAGMENT_SHADER % {"k": k, "encoded": int(self.encoded)})
            prog["tex"].value = list(range(k)) if k > 1 else 0
            prog["mvp"].write(self.mvp)
            vao = self.ctx.vertex_array(prog, [(self.pos, "3f", "in_pos"), (self.uv, "2f", "in_uv")],
                                        index_buffer=self.ibo, index_element_size=4)
            self.programs[k] = (prog, vao)
            self._owned += [prog, vao]
        return self.programs[k]

    def begin(self) -> None:
        """Set the state every frame shares (once per chunk: another scene may have run)."""
        ctx = self.ctx
        if not self.exr:
            ctx.enable_direct(GL_FRAMEBUFFER_SRGB)
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        self.bound = []
        self.drawn = 0

    def draw(self, positions: Points, indices: np.ndarray, weights: np.ndarray) -> None:
        """Queue one frame (blended positions (n, 3), the active visemes and their weights)."""
        ctx = self.ctx
        self.pos.write(np.ascontiguousarray(positions[self.vertex_of_uv], dtype="f4"))
        prog, vao = self.program(len(indices))
        prog["w"].value = tuple(weights.tolist()) if len(weights) > 1 else float(weights[0])
        for unit, i in enumerate(indices.tolist()):
            if unit >= len(self.bound) or self.bound[unit] != i:
                self.textures[i].use(location=unit)
                self.bound[unit:unit + 1] = [i]
        target = self.targets[self.drawn % 2]
        fbo = self.fbo_ms or target
        fbo.use()
        fbo.clear(*self.clear, depth=1.0)
        vao.render(ctx.TRIANGLES)
        if self.fbo_ms is not None:
            ctx.copy_framebuffer(target, self.fbo_ms)
        self.drawn += 1

    def read(self, frame: int) -> np.ndarray:
        """Frame ``frame`` (one of the last two drawn): (h, w, 3) uint8 sRGB, or float32
        linear for EXR; row 0 = top; a new array."""
        target = self.targets[frame % 2]
        if self.exr:
            data = np.frombuffer(target.read(components=3, dtype="f4"), dtype=np.float32)
        else:
            data = np.frombuffer(target.read(components=3, alignment=1), dtype=np.uint8)
        return data.reshape(self.size[1], self.size[0], 3)[::-1].copy()

    def render(self, positions: Points, mvp: np.ndarray, indices: np.ndarray,
               weights: np.ndarray) -> np.ndarray:
        """One frame, unpipelined (tests, notebooks); ``mvp`` must be the scene's."""
        self.begin()
        self.draw(positions, indices, weights)
        return self.read(0)

    def release(self) -> None:
        for obj in self._owned:
            obj.release()
        self._owned = []


def scene_key(scene: dict[str, Any]) -> str:
    """A digest of everything a Scene is built from (the per-thread GPU cache's key)."""
    h = hashlib.blake2b(digest_size=16)
    for name in ("size", "frame_format", "blend_space", "samples", "background_srgb"):
        h.update(repr(scene[name]).encode())
    for name in ("uv", "faces_uv", "vertex_of_uv"):
        h.update(np.ascontiguousarray(scene[name]).tobytes())
    for tex in scene["textures"]:
        h.update(tex.tobytes())
    return h.hexdigest()


def prepare_textures(textures: list[Image], texture_format: str) -> list[np.ndarray]:
    """Linear (h, w, 3) textures, row 0 = top (v = 1) -> GL upload arrays, row 0 = bottom.

    "srgb8": (h, w, 4) uint8, sRGB-encoded (the sampler decodes to linear before filtering);
    "float16": (h, w, 4) float16 linear, values above 1 kept.
    """
    if texture_format not in TEXTURE_FORMATS:
        raise InputError(f"texture_format {texture_format!r} is unknown; use one of {TEXTURE_FORMATS}")
    out = []
    for tex in textures:
        rgb = np.asarray(tex, dtype=np.float32)[::-1]
        if texture_format == "srgb8":
            rgba = np.empty(rgb.shape[:2] + (4,), dtype=np.uint8)
            rgba[..., :3] = np.round(srgb_encode(rgb) * 255.0).astype(np.uint8)
            rgba[..., 3] = 255
        else:
            rgba = np.ones(rgb.shape[:2] + (4,), dtype=np.float16)
            rgba[..., :3] = np.maximum(rgb, 0.0)
        out.append(rgba)
    return out


def make_scene(vertices: np.ndarray, uv: UV, faces_uv: Faces, vertex_of_uv: np.ndarray,
               textures: list[np.ndarray], camera: dict[str, Any], size: tuple[int, int],
               params: Params) -> dict[str, Any]:
    """The plain-data description of a scene that travels to workers (arrays, no paths).

    vertices : (n_visemes, n, 3) float32 metres.  textures : from `prepare_textures`.
    """
    if params.blend_space not in BLEND_SPACES:
        raise InputError(f"render.blend_space {params.blend_space!r} is unknown; use one of {BLEND_SPACES}")
    if params.frame_format not in FRAME_FORMATS:
        raise InputError(f"render.frame_format {params.frame_format!r} is unknown; use one of {FRAME_FORMATS}")
    near, far = depth_range(vertices, camera)
    scene = {"vertices": np.ascontiguousarray(vertices, dtype=np.float32),
             "uv": np.ascontiguousarray(uv, dtype=np.float32),
             "faces_uv": np.ascontiguousarray(faces_uv, dtype=np.int32),
             "vertex_of_uv": np.ascontiguousarray(vertex_of_uv, dtype=np.int64),
             "textures": textures, "size": (int(size[0]), int(size[1])),
             "mvp": camera_mvp(camera, near, far), "samples": int(params.samples),
             "blend_space": params.blend_space, "frame_format": params.frame_format,
             "background_srgb": float(params.background_srgb)}
    scene["key"] = scene_key(scene)
    return scene


def iter_frames(scene: dict[str, Any], weights: np.ndarray) -> Iterator[np.ndarray]:
    """The frames of ``weights`` (f, n_visemes), in order, each (h, w, 3) uint8 sRGB (png) or
    float32 linear (exr), row 0 = top.

    Pipelined: frame i is queued before frame i - 1 is read back, so the CPU blends the next
    frame's vertices and copies the last one out while the rasteriser works. The pixels do
    not depend on the pipelining: every frame clears and redraws all of its target.
    """
    gpu = gl.cached(scene["key"], lambda ctx: Scene(ctx, scene))
    gpu.begin()
    for i, row in enumerate(np.asarray(weights)):
        idx, w = active_visemes(row)
        gpu.draw(blend_vertices(scene["vertices"], idx, w), idx, w)
        if i > 0:
            yield gpu.read(i - 1)
    if gpu.drawn:
        yield gpu.read(gpu.drawn - 1)


def render_chunk(work: dict[str, Any]) -> list[np.ndarray]:
    """Render ``work["weights"]`` (f, n_visemes) frames of ``work["scene"]``; a ctx.map task.

    Returns f images, (h, w, 3) uint8 sRGB (png) or float32 linear (exr), row 0 = top.
    """
    return list(iter_frames(work["scene"], work["weights"]))


def encode_frame(image: np.ndarray, frame_format: str) -> bytes:
    """A frame as PNG (8-bit sRGB, lossless) or EXR (half, linear) bytes, by OpenImageIO."""
    import OpenImageIO as oiio
    h, w, c = image.shape
    # OIIO writes files, not memory; a per-thread scratch file keeps workers independent.
    path = Path(tempfile.gettempdir()) / f"visemesh-frame-{os.getpid()}-{threading.get_ident()}.{frame_format}"
    if frame_format == "png":
        spec = oiio.ImageSpec(w, h, c, oiio.UINT8)
        spec.attribute("oiio:ColorSpace", "sRGB")
        # Speed over size (frames are intermediates): zlib level 1 with libpng's "up" filter
        # alone is ~3x faster than level 1 with adaptive filtering, and the files are smaller
        # (smooth skin predicts well from the row above).
        spec.attribute("png:compressionLevel", 1)
        spec.attribute("png:filter", PNG_FILTER_UP)
    else:
        spec = oiio.ImageSpec(w, h, c, oiio.HALF)
        spec.attribute("compression", "zip")
        spec.attribute("DateTime", "")     # else OpenEXR stamps the time: not reproducible
    write_image(path, np.ascontiguousarray(image), spec)
    try:
        return path.read_bytes()
    finally:
        path.unlink(missing_ok=True)


_encoders: ThreadPoolExecutor | None = None
_encoders_lock = threading.Lock()


def encoder_pool() -> ThreadPoolExecutor:
    """The process's frame-encoding threads (OpenImageIO releases the GIL while it compresses)."""
    global _encoders
    with _encoders_lock:
        if _encoders is None:
            _encoders = ThreadPoolExecutor(max_workers=ENCODE_THREADS or os.cpu_count() or 2,
                                           thread_name_prefix="visemesh-encode")
        return _encoders


def render_encode_chunk(work: dict[str, Any]) -> dict[str, Any]:
    """`iter_frames`, each frame encoded (`encode_frame`) on the encoder threads while the
    next ones render; bytes in frame order, so the result does not depend on the threads.

    Returns {"frames": [bytes, ...], "renderer": the GL renderer's name}.
    """
    fmt = work["scene"]["frame_format"]
    pool = encoder_pool()
    pending = [pool.submit(encode_frame, f, fmt) for f in iter_frames(work["scene"], work["weights"])]
    return {"frames": [p.result() for p in pending], "renderer": gl.renderer_name()}


# -- reading inputs -----------------------------------------------------------------------------

def read_fitted(path: Path) -> dict[str, np.ndarray]:
    """fitted.npz -> {"vertices" (n, 3) float32, "faces", "part", "landmarks"}; InputError names
    the file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in ("vertices", "faces", "part", "landmarks") if k in z}
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read the fitted mesh ({exc}); re-run fit") from None
    v = data.get("vertices")
    if v is None or v.ndim != 2 or v.shape[1] != 3 or "faces" not in data:
        raise InputError(f"{path}: needs vertices (n, 3) and faces (m, 3); re-run fit")
    data["vertices"] = v.astype(np.float32)
    return data


def read_texture(path: Path) -> Image:
    """texture.exr -> (px, px, 3) float32 linear, row 0 = top; InputError names the file."""
    pixels = read_exr(path, fix="re-run bake")
    if pixels.shape[0] != pixels.shape[1]:
        raise InputError(f"{path}: a square texture expected, got {pixels.shape[1]}x"
                         f"{pixels.shape[0]}; re-run bake")
    return pixels


def check_weights(weights: np.ndarray, visemes: tuple[str, ...], where: str) -> np.ndarray:
    """weights (n_frames, n_visemes): finite, >= 0, rows summing to 1; else one-line InputError."""
    if weights.ndim != 2 or weights.shape[1] != len(visemes):
        raise InputError(f"{where}: weights of shape {weights.shape} do not match the "
                         f"{len(visemes)} fitted visemes {list(visemes)}; re-run timeline with "
                         f"the session's viseme inventory")
    if not np.all(np.isfinite(weights)) or np.any(weights < -WEIGHT_EPS):
        raise InputError(f"{where}: weights must be finite and non-negative; re-run timeline")
    sums = weights.sum(axis=1)
    if len(sums) and np.max(np.abs(sums - 1)) > 1e-3:
        bad = int(np.argmax(np.abs(sums - 1)))
        raise InputError(f"{where}: frame {bad} weights sum to {sums[bad]:.4f}, not 1; re-run timeline")
    return np.asarray(weights, dtype=np.float32)


def _per_viseme(ctx: StageContext, name: str, visemes: tuple[str, ...], what: str) -> list[Path]:
    given = ctx.input(name) or {}
    missing = [v for v in visemes if v not in given or given[v] is None or not Path(given[v]).exists()]
    if missing:
        raise InputError(f"render: no {what} for viseme(s) {missing}; run the stage that makes "
                         f"them (or capture those visemes)")
    extra = sorted(set(given) - set(visemes))
    if extra:
        raise InputError(f"render: {what} for visemes {extra} that are not in the session's "
                         f"inventory {list(visemes)}")
    return [Path(given[v]) for v in visemes]


def run(ctx: StageContext, params: Params) -> None:
    visemes = tuple(ctx.items("visemes"))
    fitted = [read_fitted(p) for p in _per_viseme(ctx, "fitted", visemes, "fitted mesh")]
    texture_paths = _per_viseme(ctx, "textures", visemes, "texture")
    textures = [read_texture(p) for p in texture_paths]
    for p, tex in zip(texture_paths, textures):
        if tex.shape != textures[0].shape:
            raise InputError(f"{p}: texture {tex.shape[1]}x{tex.shape[0]} differs from "
                             f"{visemes[0]}'s {textures[0].shape[1]}x{textures[0].shape[0]}; "
                             f"bake every viseme at one texture_px")
    n = len(fitted[0]["vertices"])
    for v, f in zip(visemes, fitted):
        if len(f["vertices"]) != n or not np.array_equal(f["faces"], fitted[0]["faces"]):
            raise InputError(f"fit[{v}]: topology differs from fit[{visemes[0]}] ({len(f['vertices'])} "
                             f"vs {n} vertices); every viseme must be fitted to one template")
    atlas_path = Path(ctx.input("atlas"))
    with np.load(atlas_path, allow_pickle=False) as z:
        uv, faces_uv, vertex_of_uv = z["uv"], z["faces_uv"], z["vertex_of_uv"]
    if len(faces_uv) != len(fitted[0]["faces"]) or vertex_of_uv.max(initial=0) >= n:
        raise InputError(f"{atlas_path}: atlas ({len(faces_uv)} faces) does not match the fitted "
                         f"mesh ({len(fitted[0]['faces'])} faces, {n} vertices); re-run uv_atlas")
    weights_path = Path(ctx.input("weights"))
    weights = check_weights(np.load(weights_path, allow_pickle=False), visemes, str(weights_path))

    width, height = (int(s) for s in ctx.setting("render.size"))
    # Frame every viseme's skin at once, so the camera does not depend on which one is neutral.
    part = fitted[0].get("part")
    camera = framing_camera(np.concatenate([f["vertices"] for f in fitted]).astype(np.float64),
                            None if part is None else np.tile(part, len(fitted)),
                            (width, height), params.fov_y_deg, params.margin,
                            head_frame(fitted[0]["vertices"], fitted[0].get("landmarks")))
    scene = make_scene(np.stack([f["vertices"] for f in fitted]), uv, faces_uv, vertex_of_uv,
                       prepare_textures(textures, params.texture_format), camera,
                       (width, height), params)
    # One chunk per worker when there are many frames: every chunk carries the whole scene
    # (all textures) to its worker, which costs as much as rendering at 2048 px textures.
    per_chunk = max(CHUNK_FRAMES, -(-len(weights) // max(ctx.workers, 1)))
    work = [{"scene": scene, "weights": weights[i:i + per_chunk]}
            for i in range(0, len(weights), per_chunk)]
    out = ctx.output("frames")
    ext = params.frame_format
    i, renderer = 0, "none (no frames)"
    for chunk in ctx.map(render_encode_chunk, work):
        renderer = chunk["renderer"]
        for data in chunk["frames"]:
            (out / f"frame_{i:05d}.{ext}").write_bytes(data)
            i += 1
    ctx.log.info("rendered %d frames at %dx%d", i, width, height)
    write_json(ctx.output("report"), {
        "frames": i, "fps": ctx.setting("render.fps"), "size": [width, height],
        "frame_format": ext, "visemes": list(visemes), "blend_space": params.blend_space,
        "texture_format": params.texture_format, "camera": camera, "renderer": renderer})


STAGE = Stage(name="render", version=VERSION, params=Params,
              inputs={"fitted": "fit.fitted", "textures": "texture.texture",
                      "atlas": "uv_atlas.atlas", "weights": "timeline.weights"},
              outputs={"frames": "frames/", "report": "render.json"},
              settings=("render.fps", "render.size"),
              publish={"frames": "frames/"},
              tools=("moderngl", "OpenImageIO"),
              run=run)
