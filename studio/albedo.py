"""The subject's ground-truth albedo: procedural skin colour, the texture and colour lookups.

Linear Rec.709 throughout. The skin's albedo is procedural (seeded value noise, blush, lips,
brows, eyes, hair) at the skin grid's parameters; its creases depend on the mouth shape: the
nasolabial folds and the mouth-corner creases deepen with spreading and jaw opening, fine lip
lines appear when the lips round (`crease_depth`), so that blending textures (docs/method.md
step 5) visibly matters. The mouth interior's parts have flat colours (`PART_ALBEDO`).
`texture` is the albedo in the mesh's uv layout (row 0 = top = v 1, the bake stage's
convention), `albedo_uv` at texture coordinates and `albedo_at` at 3D points near the surface.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from studio.head import SHAPE, angles, gauss, rest_skin, smoothstep, vermilion_border
from studio.mouth import mouth_shape
from studio.subject import PART_UV, SKIN_V0, mesh
from visemesh.registration.generic_face import CAVITY, LOWER_TEETH, SKIN, TONGUE, UPPER_TEETH

PART_ALBEDO = {
    UPPER_TEETH: (0.62, 0.58, 0.48),
    LOWER_TEETH: (0.60, 0.56, 0.46),
    TONGUE: (0.50, 0.19, 0.19),
    CAVITY: (0.035, 0.012, 0.012),
}


_NOISE_SEED = 20240611


@lru_cache(maxsize=4)
def _lattice(seed: int, n: int) -> np.ndarray:
    return np.random.default_rng(seed).random((n, n))


def _value_noise(a: np.ndarray, b: np.ndarray, cell: float, seed: int) -> np.ndarray:
    """Smooth seeded noise in [-1, 1] at surface coordinates (metres), features ~ cell size."""
    n = 512
    grid = _lattice(seed, n)
    fa, fb = a / cell, b / cell
    ia, ib = np.floor(fa).astype(np.int64), np.floor(fb).astype(np.int64)
    ta, tb = fa - ia, fb - ib
    ta, tb = ta * ta * (3 - 2 * ta), tb * tb * (3 - 2 * tb)
    ia, ib = ia % n, ib % n
    ja, jb = (ia + 1) % n, (ib + 1) % n
    v = (
        grid[ib, ia] * (1 - ta) * (1 - tb)
        + grid[ib, ja] * ta * (1 - tb)
        + grid[jb, ia] * (1 - ta) * tb
        + grid[jb, ja] * ta * tb
    )
    return 2 * v - 1


def _curve_distance(x: np.ndarray, y: np.ndarray, p0, p1, p2, n: int = 40) -> np.ndarray:
    """Distance (metres) from points to a quadratic Bezier curve, sampled at n points."""
    tt = np.linspace(0, 1, n)
    cx = (1 - tt) ** 2 * p0[0] + 2 * (1 - tt) * tt * p1[0] + tt**2 * p2[0]
    cy = (1 - tt) ** 2 * p0[1] + 2 * (1 - tt) * tt * p1[1] + tt**2 * p2[1]
    d = np.full(x.shape, np.inf)
    for qx, qy in zip(cx, cy):
        d = np.minimum(d, (x - qx) ** 2 + (y - qy) ** 2)
    return np.sqrt(d)


def crease_depth(viseme: str) -> dict[str, float]:
    """How dark (0..1) the shape-dependent creases are for a viseme."""
    s = mouth_shape(viseme)
    open_ = min(s.jaw_rad / 0.22, 1.0)
    return {
        "nasolabial": 0.10 + 0.45 * s.spread + 0.12 * open_,
        "corner": 0.04 + 0.55 * s.spread + 0.10 * open_,
        "lip_lines": 0.45 * s.round,
    }


def skin_albedo(s: np.ndarray, t: np.ndarray, viseme: str) -> np.ndarray:
    """Linear Rec.709 albedo of skin at grid parameters (s, t): (..., 3) float64 in [0, 1]."""
    phi, lat = angles(s, t)
    rest = rest_skin(phi, lat)
    x, y = rest[..., 0], rest[..., 1]
    frontness = np.cos(phi)
    front = smoothstep(0.0, 0.4, frontness)
    a, b = phi * 0.085, lat * 0.117  # ~ arc length on the head, metres
    sh = SHAPE
    rgb = np.empty(x.shape + (3,))
    rgb[...] = (0.54, 0.33, 0.245)
    blotch = _value_noise(a, b, 0.009, _NOISE_SEED)
    pores = _value_noise(a + 3.1, b + 1.7, 0.0016, _NOISE_SEED + 1)
    rgb *= (1 + 0.07 * blotch + 0.05 * pores)[..., None]
    for sx in (-1, 1):
        blush = gauss(x, y, sx * 0.045, -0.025, 0.018, 0.016) * front
        rgb *= 1 + blush[..., None] * np.array([0.10, -0.06, -0.05])
    # Hair: above the hairline at the front, everywhere behind the ears and on top.
    hair = np.maximum(
        smoothstep(sh.hairline_y - 0.004, sh.hairline_y + 0.006, y),
        smoothstep(-0.1, -0.45, frontness) * smoothstep(-0.06, -0.03, y),
    )
    strands = 1 + 0.35 * _value_noise(a * 6.0, b * 0.6, 0.003, _NOISE_SEED + 2)
    hair_rgb = np.stack([0.055 * strands, 0.036 * strands, 0.024 * strands], -1)
    # Brows: arcs above the eyes.
    brow = np.zeros_like(x)
    for sx in (-1, 1):
        xx = sx * x - 0.014
        arc_y = 0.030 + 0.006 * np.sin(np.pi * np.clip(xx / 0.036, 0, 1))
        brow = np.maximum(
            brow,
            smoothstep(0.0035, 0.0015, np.abs(y - arc_y))
            * smoothstep(-0.002, 0.003, xx)
            * smoothstep(0.040, 0.034, xx),
        )
    brow *= front * (0.8 + 0.2 * strands)
    rgb = rgb * (1 - brow[..., None]) + brow[..., None] * np.array([0.05, 0.033, 0.022])
    # Eyes: sclera, iris, pupil painted on the eyeball bulge.
    for sx in (-1, 1):
        ex, ey = (x - sx * sh.eye_x) / 0.011, (y - sh.eye_y) / 0.0045
        sclera = smoothstep(1.05, 0.9, np.hypot(ex, ey)) * front
        rr = np.hypot(x - sx * sh.eye_x, y - sh.eye_y)
        iris = smoothstep(0.0058, 0.0052, rr) * sclera
        pupil = smoothstep(0.0022, 0.0018, rr) * sclera
        rgb = rgb * (1 - sclera[..., None]) + sclera[..., None] * np.array([0.66, 0.62, 0.58])
        rgb = rgb * (1 - iris[..., None]) + iris[..., None] * np.array([0.10, 0.07, 0.04])
        rgb = rgb * (1 - pupil[..., None]) + pupil[..., None] * 0.01
    # Lips: redder and darker, with soft edges.
    m, xc = sh.mouth_y, sh.mouth_half_width
    prof = np.sqrt(np.clip(1 - (x / xc) ** 2, 0, 1))
    above, below = vermilion_border(x)
    top_edge, bottom_edge = m + above, m - below
    lip = (
        smoothstep(0.0009, -0.0009, y - top_edge)
        * smoothstep(-0.0009, 0.0009, y - bottom_edge)
        * (prof > 0)
        * front
    )
    rgb = rgb * (1 - lip[..., None]) + lip[..., None] * np.array([0.40, 0.13, 0.12]) * (
        1 + 0.05 * pores[..., None]
    )
    # Shape-dependent creases (PAPER.md step 5: the detail blending geometry alone loses).
    depth = crease_depth(viseme)
    dark = np.zeros_like(x)
    for sx in (-1, 1):
        d = _curve_distance(x, y, (sx * 0.016, -0.036), (sx * 0.036, -0.048), (sx * 0.038, -0.079))
        dark += depth["nasolabial"] * np.exp(-0.5 * (d / 0.0011) ** 2)
        d = _curve_distance(
            x,
            y,
            (sx * (xc + 0.0005), m),
            (sx * (xc + 0.005), m - 0.002),
            (sx * (xc + 0.008), m - 0.012),
        )
        dark += depth["corner"] * np.exp(-0.5 * (d / 0.0007) ** 2)
    lines = np.abs(np.sin(np.pi * x / 0.0028)) ** 12 * lip
    # Where the lips meet: a thin dark line, seen when the mouth is closed.
    dark += 0.45 * np.exp(-0.5 * ((y - m) / 0.0005) ** 2) * (prof > 0)
    dark += depth["lip_lines"] * lines
    rgb *= (1 - np.clip(dark, 0, 0.8) * front)[..., None]
    rgb = rgb * (1 - hair[..., None]) + hair[..., None] * hair_rgb
    return np.clip(rgb, 0.0, 1.0)


def albedo_uv(uv: np.ndarray, part: np.ndarray, viseme: str) -> np.ndarray:
    """Albedo (linear Rec.709, (n, 3)) at texture coordinates of the given parts."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    part = np.asarray(part).reshape(-1)
    out = np.zeros((len(uv), 3))
    skin = part == SKIN
    if skin.any():
        s = 2 * uv[skin, 0] - 1
        t = (uv[skin, 1] - SKIN_V0) / (1 - SKIN_V0)
        out[skin] = skin_albedo(s, t, viseme)
    for code, rgb in PART_ALBEDO.items():
        out[part == code] = rgb
    return out


@lru_cache(maxsize=4)
def texture(viseme: str, px: int = 1024) -> np.ndarray:
    """The ground-truth albedo texture (px, px, 3) float32, linear Rec.709, row 0 = v 1.

    The skin fills v in [SKIN_V0, 1]; the bottom strip holds one patch per interior part.
    """
    v = 1.0 - (np.arange(px) + 0.5) / px
    u = (np.arange(px) + 0.5) / px
    U, V = np.meshgrid(u, v)
    img = np.zeros((px, px, 3))
    skin = V >= SKIN_V0
    img[skin] = skin_albedo(2 * U[skin] - 1, (V[skin] - SKIN_V0) / (1 - SKIN_V0), viseme)
    strip = ~skin
    for code, (pu, _) in PART_UV.items():
        sel = strip & (np.abs(U - pu) <= 0.125)
        img[sel] = PART_ALBEDO[code]
    return img.astype(np.float32)


@lru_cache(maxsize=4)
def _surface_samples(viseme: str):
    """Dense samples of the GT surface (6 per triangle + vertices) with their uv and part."""
    from scipy.spatial import cKDTree

    g = mesh(viseme)
    w = np.array(
        [
            [1, 0, 0],
            [0, 1, 0],
            [0, 0, 1],
            [1 / 3, 1 / 3, 1 / 3],
            [2 / 3, 1 / 6, 1 / 6],
            [1 / 6, 2 / 3, 1 / 6],
            [1 / 6, 1 / 6, 2 / 3],
        ]
    )
    tri = g.faces
    pts = np.einsum("sj,mjk->msk", w, g.vertices[tri]).reshape(-1, 3)
    uv = np.einsum("sj,mjk->msk", w, g.uv[tri].astype(np.float64)).reshape(-1, 2)
    part = np.repeat(g.part[tri[:, 0]], len(w))
    return cKDTree(pts), uv, part


def albedo_at(points: np.ndarray, viseme: str) -> np.ndarray:
    """Linear Rec.709 albedo (n, 3) of the GT surface nearest each 3D point (scanner frame).

    points : (n, 3) metres, on or near the surface of `mesh(viseme)`.
    """
    tree, uv, part = _surface_samples(viseme)
    _, idx = tree.query(np.asarray(points, np.float64).reshape(-1, 3))
    return albedo_uv(uv[idx], part[idx], viseme)
