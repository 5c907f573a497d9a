"""The synthetic subject of the virtual studio: one person's head, per viseme, with ground truth.

This module holds the subject's ground-truth mesh: `mesh(viseme)`, vertices, faces, per-vertex
uv and part codes (skin 0, upper_teeth 1, lower_teeth 2, tongue 3, cavity 4, the template's
codes), in the scanner frame (scanner at the origin looking down -z, +y up; the face around
z = -0.5 m looking toward +z; metres), and its uv layout (`SKIN_V0`, `PART_UV`). The skin is the
head's parametric surface (studio/head.py) sampled on one grid, with a slit between the lips
whose lower edge is a separate row of vertices, so the mouth can open; the mouth interior
(teeth rows, tongue, a dark cavity) sits behind the lips. A viseme's mesh is that rest mesh
deformed by its mouth shape (studio/mouth.py). The rest of the ground truth lives beside it:

- studio/landmarks.py : `landmarks(viseme)`, iBUG-68 points on the mesh, and their JSON.
- studio/albedo.py    : `texture(viseme)`, the albedo in the mesh's uv layout, and
                        `albedo_at(points, viseme)`, linear RGB of the surface nearest 3D points.
- studio/scanner.py   : `range_image(...)`, what the emulated range finder measures (depth
                        noise, outliers, holes), on its `ScannerGrid`.

This is a different person from the generic template (visemesh/registration/generic_face.py):
its own head shape parameters (`HeadShape`: a superellipse head rather than the template's
height field), proportions and topology; fitting has to find this shape. Measured against the
template after a least-squares similarity alignment on iBUG points 17-67: 4.7 mm rms landmark
residual and a 3.9 mm median skin-to-skin gap over the face; relative to the interocular width
its eyes are 16 % narrower, its nose 9 % narrower, 9 % longer and 20 % less prominent, its lower
face (nose to chin) 8 % longer (tests/studio/test_subject.py checks this).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from studio.head import SHAPE, angles, rest_skin
from studio.mouth import deform, mouth_shape
from visemesh.registration.generic_face import CAVITY, LOWER_TEETH, SKIN, TONGUE, UPPER_TEETH

# Where the head sits in the scanner frame: its centre 0.58 m in front of the scanner, so the
# cheeks are near z = -0.49 and the nose tip near -0.47.
HEAD_CENTRE_M = np.array([0.0, 0.0, -0.58])

# The texture's bottom strip holds the mouth interior; the skin fills v in [SKIN_V0, 1].
SKIN_V0 = 0.125
PART_UV = {
    UPPER_TEETH: (0.125, 0.0625),
    LOWER_TEETH: (0.375, 0.0625),
    TONGUE: (0.625, 0.0625),
    CAVITY: (0.875, 0.0625),
}

GRID_U, GRID_V = 241, 201  # skin grid; odd, so the middle row is the mouth line


@dataclass(frozen=True)
class Mesh:
    """A ground-truth mesh, scanner frame.

    vertices : (n, 3) float64 metres.   faces : (m, 3) int32.   uv : (n, 2) float32 in [0, 1],
    v up.   part : (n,) uint8 part codes (the template's:
    `visemesh.registration.generic_face.SKIN`, ...).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    part: np.ndarray


@lru_cache(maxsize=1)
def topology() -> dict:
    """The skin grid, its lip slit and the interior parts: everything but the positions."""
    nu, nv = GRID_U, GRID_V
    s = np.linspace(-1, 1, nu)
    t = np.linspace(0, 1, nv)
    S, T = np.meshgrid(s, t)  # (nv, nu), row j = height
    phi, lat = angles(S, T)
    rest = rest_skin(phi, lat)
    index = np.arange(nu * nv).reshape(nv, nu)
    jm = nv // 2
    slit_cols = np.flatnonzero(
        (np.abs(rest[jm, :, 0]) < SHAPE.mouth_half_width) & (np.cos(phi[jm]) > 0)
    )
    # The lower lip's edge: copies of the slit vertices, used by the faces below the mouth line.
    lower = np.arange(nu * nv, nu * nv + len(slit_cols))
    remap = index.copy()
    remap_row = remap[jm].copy()
    remap_row[slit_cols] = lower
    quads = []
    for j in range(nv - 1):
        # Row jm is the mouth line: the faces below it (j = jm - 1) take the lower lip's copies.
        bottom = index[j]
        top = remap_row if j + 1 == jm else index[j + 1]
        a, b, c, d = bottom[:-1], bottom[1:], top[1:], top[:-1]
        quads.append(np.stack([a, b, c, a, c, d], axis=1).reshape(-1, 3))
    faces = np.concatenate(quads)
    rest_flat = rest.reshape(-1, 3)
    param = np.stack([S.ravel(), T.ravel()], axis=1)
    skin_rest = np.concatenate([rest_flat, rest_flat[index[jm, slit_cols]]])
    skin_param = np.concatenate([param, param[index[jm, slit_cols]]])
    uv = np.stack([(skin_param[:, 0] + 1) / 2, SKIN_V0 + (1 - SKIN_V0) * skin_param[:, 1]], 1)
    is_lower = np.zeros(len(skin_rest), bool)
    is_lower[lower] = True
    is_upper_slit = np.zeros(len(skin_rest), bool)
    is_upper_slit[index[jm, slit_cols]] = True
    parts = [(skin_rest, faces, uv, np.full(len(skin_rest), SKIN, np.uint8))]
    z_lip = float(rest[jm, nu // 2, 2])
    parts += _interior(z_lip)
    verts, fcs, uvs, codes, off = [], [], [], [], 0
    for v, f, u, c in parts:
        verts.append(v)
        fcs.append(f + off)
        uvs.append(u)
        codes.append(c)
        off += len(v)
    n_skin = len(skin_rest)
    rest_all = np.concatenate(verts)
    return {
        "rest": rest_all,
        "faces": np.concatenate(fcs).astype(np.int32),
        "uv": np.concatenate(uvs).astype(np.float32),
        "part": np.concatenate(codes),
        "is_lower": np.r_[is_lower, np.zeros(len(rest_all) - n_skin, bool)],
        "is_upper_slit": np.r_[is_upper_slit, np.zeros(len(rest_all) - n_skin, bool)],
    }


def _sheet(nu: int, nv: int, point) -> tuple[np.ndarray, np.ndarray]:
    """A (nu x nv) grid surface from point(a, b) with a, b in [0, 1]: vertices, faces."""
    a, b = np.meshgrid(np.linspace(0, 1, nu), np.linspace(0, 1, nv))
    v = point(a.ravel(), b.ravel())
    idx = np.arange(nu * nv).reshape(nv, nu)
    q0, q1, q2, q3 = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    f = np.stack([q0, q1, q2, q0, q2, q3], axis=-1).reshape(-1, 3)
    return v, f


def _interior(z_lip: float) -> list:
    """Teeth rows, tongue and cavity at rest (closed jaw), local frame."""
    m = SHAPE.mouth_y
    out = []

    def arch(z0: float, y_top: float, y_bottom: float):
        def point(a, b):
            x = (a - 0.5) * 0.046
            z = z0 - x**2 / 0.05  # the dental arch curves back
            return np.stack([x, y_bottom + b * (y_top - y_bottom), z], 1)

        return point

    # Upper incisors end 2.5 mm below the lip line, hidden by the closed lower lip; the lower
    # row sits behind them (overbite).
    for code, pt in (
        (UPPER_TEETH, arch(z_lip - 0.0075, m + 0.007, m - 0.0025)),
        (LOWER_TEETH, arch(z_lip - 0.0095, m - 0.0015, m - 0.011)),
    ):
        v, f = _sheet(25, 6, pt)
        out.append((v, f, _part_uv(code, len(v)), np.full(len(v), code, np.uint8)))

    def tongue(a, b):
        # The dorsum of the tongue: a dome from the back of the mouth to just behind the teeth.
        ang = (a - 0.5) * np.pi
        x = 0.019 * np.sin(ang)
        z = z_lip - 0.052 + 0.036 * b * (0.6 + 0.4 * np.cos(ang))
        y = m - 0.017 + 0.007 * np.cos(ang) * np.sin(np.pi * (0.15 + 0.85 * b))
        return np.stack([x, y, z], 1)

    v, f = _sheet(17, 13, tongue)
    out.append((v, f, _part_uv(TONGUE, len(v)), np.full(len(v), TONGUE, np.uint8)))

    def cavity(a, b):
        # A bag behind the teeth whose rim stays behind the lips: what an open mouth shows.
        ang = (a - 0.5) * np.pi * 0.95  # around, left to right
        el = (b - 0.5) * np.pi * 0.9  # bottom to top
        x = 0.026 * np.sin(ang) * np.cos(el)
        y = m - 0.003 + 0.013 * np.sin(el)
        z = z_lip - 0.018 - 0.040 * np.cos(ang) * np.cos(el)
        return np.stack([x, y, z], 1)

    v, f = _sheet(25, 19, cavity)
    out.append((v, f, _part_uv(CAVITY, len(v)), np.full(len(v), CAVITY, np.uint8)))
    return out


def _part_uv(code: int, n: int) -> np.ndarray:
    return np.tile(np.array(PART_UV[code], np.float64), (n, 1))


@lru_cache(maxsize=16)
def mesh(viseme: str) -> Mesh:
    """The ground-truth mesh of one viseme (scanner frame, metres); same topology for all."""
    topo = topology()
    local = deform(topo["rest"], mouth_shape(viseme), topo)
    return Mesh(
        vertices=local + HEAD_CENTRE_M, faces=topo["faces"], uv=topo["uv"], part=topo["part"]
    )
