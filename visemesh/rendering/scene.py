"""The GPU scene that rasterises the talking face: shaders, uploaded textures and buffers, and
the pipelined frame loop.

A scene is plain data (`make_scene`: arrays, no paths) that travels to worker processes; each
worker thread builds its `Scene` (GPU resources) once in its own EGL context
(`visemesh.rendering.gl.cached`). The texture blend happens in a fragment shader that samples
only the K visemes active in the frame; sRGB-stored textures are decoded to linear by the
sampler before filtering, so blending stays in linear light. The mesh is rasterised unlit with
multisampling into an sRGB framebuffer whose resolve averages in linear light.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline import InputError
from visemesh.formats import UV, Faces, Image, Points
from visemesh.params_check import check_params
from visemesh.rendering import gl
from visemesh.rendering.blend import BLEND_SPACES, active_visemes, blend_vertices
from visemesh.rendering.framing import camera_mvp, depth_range
from visemesh.texture.images import srgb_decode, srgb_encode

GL_SRGB8_ALPHA8 = 0x8C43
GL_FRAMEBUFFER_SRGB = 0x8DB9
TEXTURE_FORMATS = ("srgb8", "float16")
FRAME_FORMATS = ("png", "exr")


@dataclass(frozen=True)
class Params:
    fov_y_deg: float = 20.0  # vertical field of view of the framing camera
    margin: float = 1.15  # frame height / face height
    samples: int = 4  # multisampling; 0 or 1 = off
    blend_space: str = "linear"  # linear | encoded (the paper's plain RGB blend)
    texture_format: str = "srgb8"  # srgb8 (fast, 8-bit sRGB) | float16 (HDR, exact)
    frame_format: str = "png"  # png (sRGB 8-bit) | exr (linear half float)
    background_srgb: float = 0.0  # grey level of the background, sRGB in [0, 1]

    def __post_init__(self) -> None:
        check_params(
            self,
            non_negative=("samples",),
            positive=("margin",),
            fractions=("background_srgb",),
            ranges={"fov_y_deg": (1, 179)},
            choices={
                "blend_space": BLEND_SPACES,
                "texture_format": TEXTURE_FORMATS,
                "frame_format": FRAME_FORMATS,
            },
        )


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
                t = ctx.texture(
                    tex.shape[1::-1], 4, np.ascontiguousarray(tex), internal_format=GL_SRGB8_ALPHA8
                )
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

        colours = [colour_target(), colour_target()]  # two resolve targets: the pipeline
        if samples:
            # sRGB multisample buffer: the resolve averages samples in linear light.
            if self.exr:
                colour_ms = ctx.renderbuffer(self.size, 4, samples=samples, dtype="f4")
            else:
                colour_ms = ctx.texture(
                    self.size,
                    4,
                    samples=samples,
                    renderbuffer=True,
                    internal_format=GL_SRGB8_ALPHA8,
                )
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
        self.bound: list[int] = []  # texture index bound to each unit
        self.drawn = 0  # frames drawn; frame j sits in targets[j % 2]
        bg = float(srgb_decode(scene["background_srgb"]))
        self.clear = (bg, bg, bg, 1.0)

    def program(self, k: int) -> tuple[Any, Any]:
        if k not in self.programs:
            prog = self.ctx.program(
                vertex_shader=VERTEX_SHADER,
                fragment_shader=FRAGMENT_SHADER % {"k": k, "encoded": int(self.encoded)},
            )
            prog["tex"].value = list(range(k)) if k > 1 else 0
            prog["mvp"].write(self.mvp)
            vao = self.ctx.vertex_array(
                prog,
                [(self.pos, "3f", "in_pos"), (self.uv, "2f", "in_uv")],
                index_buffer=self.ibo,
                index_element_size=4,
            )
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
                self.bound[unit : unit + 1] = [i]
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

    def render(
        self, positions: Points, mvp: np.ndarray, indices: np.ndarray, weights: np.ndarray
    ) -> np.ndarray:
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
        raise InputError(
            f"texture_format {texture_format!r} is unknown; use one of {TEXTURE_FORMATS}"
        )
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


def make_scene(
    vertices: np.ndarray,
    uv: UV,
    faces_uv: Faces,
    vertex_of_uv: np.ndarray,
    textures: list[np.ndarray],
    camera: dict[str, Any],
    size: tuple[int, int],
    params: Params,
) -> dict[str, Any]:
    """The plain-data description of a scene that travels to workers (arrays, no paths).

    vertices : (n_visemes, n, 3) float32 metres.  textures : from `prepare_textures`.
    """
    if params.blend_space not in BLEND_SPACES:
        raise InputError(
            f"render.blend_space {params.blend_space!r} is unknown; use one of {BLEND_SPACES}"
        )
    if params.frame_format not in FRAME_FORMATS:
        raise InputError(
            f"render.frame_format {params.frame_format!r} is unknown; use one of {FRAME_FORMATS}"
        )
    near, far = depth_range(vertices, camera)
    scene = {
        "vertices": np.ascontiguousarray(vertices, dtype=np.float32),
        "uv": np.ascontiguousarray(uv, dtype=np.float32),
        "faces_uv": np.ascontiguousarray(faces_uv, dtype=np.int32),
        "vertex_of_uv": np.ascontiguousarray(vertex_of_uv, dtype=np.int64),
        "textures": textures,
        "size": (int(size[0]), int(size[1])),
        "mvp": camera_mvp(camera, near, far),
        "depth_range_m": (float(near), float(far)),
        "samples": int(params.samples),
        "blend_space": params.blend_space,
        "frame_format": params.frame_format,
        "background_srgb": float(params.background_srgb),
    }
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
