"""Helpers for the rendering tests: uniform textures, a scene of synthetic data, PNG decoding,
numbered PNG frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from visemesh.rendering.framing import framing_camera
from visemesh.rendering.scene import Params, make_scene, prepare_textures


def uniform_textures(colours, px=16):
    return np.asarray([np.broadcast_to(np.asarray(c, np.float32), (px, px, 3)) for c in colours])


def scene_for(data, size=(64, 64), **params):
    p = Params(**params)
    cam = framing_camera(
        data["vertices"].reshape(-1, 3).astype(np.float64), None, size, p.fov_y_deg, p.margin
    )
    tex = prepare_textures(list(data["textures"]), p.texture_format)
    return make_scene(
        data["vertices"], data["uv"], data["faces_uv"], data["vertex_of_uv"], tex, cam, size, p
    )


def decode_png(data: bytes, tmp_path: Path) -> np.ndarray:
    import OpenImageIO as oiio

    path = tmp_path / "frame.png"
    path.write_bytes(data)
    buf = oiio.ImageBuf(str(path))
    return buf.get_pixels(oiio.UINT8)


def write_frames(folder: Path, n: int, size=(64, 48)) -> Path:
    import OpenImageIO as oiio

    folder.mkdir(parents=True, exist_ok=True)
    w, h = size
    for i in range(n):
        img = np.zeros((h, w, 3), np.uint8)
        img[..., 0] = 40 + 6 * i  # a ramp in red identifies the frame
        img[..., 1] = 120
        out = oiio.ImageOutput.create(str(folder / f"frame_{i:05d}.png"))
        out.open(str(folder / f"frame_{i:05d}.png"), oiio.ImageSpec(w, h, 3, oiio.UINT8))
        out.write_image(img)
        out.close()
    return folder
