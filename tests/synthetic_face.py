"""A tiny seeded synthetic "face" with the shapes of the fit / uv_atlas / bake contracts.

Used by tests/stages/test_render.py, test_export.py, test_encode.py and bench/render.py until the real
geometry and texture stages exist: a curved skin sheet around z = -0.5 m facing +z, a mouth
whose lower lip opens per viseme, and a cavity sheet (part 4) behind it; an atlas with one UV
seam; textures that differ per viseme (tint + checker), linear light.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def face(n_visemes: int = 3, grid: int = 24, texture_px: int = 64, seed: int = 0) -> dict:
    """vertices (V, n, 3) float32, faces (m, 3) int32, part (n,) uint8, uv (k, 2) float32,
    faces_uv (m, 3) int32, vertex_of_uv (k,) int32, textures (V, px, px, 3) float32 linear."""
    rng = np.random.default_rng(seed)
    s = np.linspace(-1.0, 1.0, grid)
    gx, gy = np.meshgrid(s, s)  # row 0 = bottom (y = -1)
    skin = np.stack([0.08 * gx, 0.10 * gy, -0.5 + 0.04 * (1 - 0.5 * (gx**2 + gy**2))], -1).reshape(
        -1, 3
    )
    cavity = skin.copy()
    cavity[:, :2] *= 0.35
    cavity[:, 1] -= 0.03
    cavity[:, 2] = -0.52
    base = np.concatenate([skin, cavity])
    n_skin = len(skin)
    part = np.zeros(len(base), np.uint8)
    part[n_skin:] = 4

    def quads(offset: int) -> np.ndarray:
        i, j = np.meshgrid(np.arange(grid - 1), np.arange(grid - 1))
        a = (j * grid + i).ravel() + offset
        b, c, d = a + 1, a + grid + 1, a + grid
        return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])

    faces = np.concatenate([quads(0), quads(n_skin)]).astype(np.int32)
    # Mouth: skin vertices near (0, -0.04 m) below the mouth line move down by an amount per viseme.
    mouth = np.exp(-(((skin[:, 0]) / 0.03) ** 2 + ((skin[:, 1] + 0.04) / 0.02) ** 2))
    lower = skin[:, 1] < -0.04
    vertices = []
    for v in range(n_visemes):
        opening = 0.0 if v == 0 else 0.004 + 0.012 * rng.random()
        shape = base.copy()
        shape[:n_skin, 1] -= opening * mouth * lower
        shape[:n_skin, 2] += 0.002 * v * mouth
        vertices.append(shape)
    vertices = np.asarray(vertices, np.float32)

    # Atlas: skin in the left 60 % of the square, cavity in the right part; two charts = a seam.
    uv_skin = np.stack([(gx.ravel() + 1) / 2 * 0.6, (gy.ravel() + 1) / 2], 1)
    uv_cav = np.stack([0.65 + (gx.ravel() + 1) / 2 * 0.3, 0.2 + (gy.ravel() + 1) / 2 * 0.3], 1)
    uv = np.concatenate([uv_skin, uv_cav]).astype(np.float32)
    vertex_of_uv = np.arange(len(uv), dtype=np.int32)
    faces_uv = faces.copy()

    # Textures: row 0 = top = v = 1. A checker (skin detail) tinted per viseme.
    y, x = np.mgrid[0:texture_px, 0:texture_px] / texture_px
    checker = (((x * 8).astype(int) + (y * 8).astype(int)) % 2).astype(np.float32)
    textures = []
    for v in range(n_visemes):
        tint = np.array([0.55, 0.35, 0.25]) * (0.6 + 0.4 * rng.random(3))
        tex = tint * (0.7 + 0.3 * checker[..., None])
        textures.append(tex)
    textures = np.asarray(textures, np.float32)
    return {
        "vertices": vertices,
        "faces": faces,
        "part": part,
        "uv": uv,
        "faces_uv": faces_uv,
        "vertex_of_uv": vertex_of_uv,
        "textures": textures,
    }


def write_inputs(data: dict, folder: Path, visemes: tuple[str, ...], weights: np.ndarray) -> dict:
    """Write the upstream files render reads; returns render's inputs dict."""
    import OpenImageIO as oiio

    folder.mkdir(parents=True, exist_ok=True)
    fitted, textures = {}, {}
    landmarks = np.full(68, -1, np.int32)
    for i, v in enumerate(visemes):
        fitted[v] = folder / f"fitted_{v}.npz"
        np.savez(
            fitted[v],
            vertices=data["vertices"][i],
            faces=data["faces"],
            part=data["part"],
            landmarks=landmarks,
        )
        textures[v] = folder / f"texture_{v}.exr"
        tex = data["textures"][i]
        spec = oiio.ImageSpec(tex.shape[1], tex.shape[0], 3, oiio.HALF)
        out = oiio.ImageOutput.create(str(textures[v]))
        out.open(str(textures[v]), spec)
        out.write_image(np.ascontiguousarray(tex))
        out.close()
    atlas = folder / "atlas.npz"
    np.savez(atlas, uv=data["uv"], faces_uv=data["faces_uv"], vertex_of_uv=data["vertex_of_uv"])
    weights_path = folder / "weights.npy"
    np.save(weights_path, np.asarray(weights, np.float32))
    return {"fitted": fitted, "textures": textures, "atlas": atlas, "weights": weights_path}


def sine_weights(n_frames: int, n_visemes: int) -> np.ndarray:
    """Rows summing to 1 that ease between consecutive visemes (timeline's shape)."""
    w = np.zeros((n_frames, n_visemes), np.float32)
    for i in range(n_frames):
        u = (i % 10) / 10
        a = (i // 10) % n_visemes
        b = (a + 1) % n_visemes
        s = (1 - np.cos(np.pi * u)) / 2
        w[i, a] += 1 - s
        w[i, b] += s
    return w
