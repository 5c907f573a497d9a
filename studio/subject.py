"""The synthetic subject of the virtual studio: one person's head, per viseme, with ground truth.

What it gives (all in the scanner frame: scanner at the origin looking down -z, +y up; the face
around z = -0.5 m looking toward +z; metres):

- `mesh(viseme)`      : the ground-truth mesh of that mouth shape: vertices, faces, per-vertex
                        uv, part codes (skin 0, upper_teeth 1, lower_teeth 2, tongue 3, cavity 4,
                        the template's codes) and `landmarks(viseme)`, iBUG-68 points on it.
- `texture(viseme)`   : the ground-truth albedo in the mesh's uv layout, linear Rec.709, row 0
                        = top = v 1 (the bake stage's convention).
- `albedo_at(points, viseme)` : linear RGB of the surface nearest to 3D points.
- `range_image(...)`  : what the emulated range finder measures (depth noise, outliers, holes).

Method. The skin is one parametric surface: a superellipsoid head with face features added as
smooth bumps (nose, brows, eye sockets, cheekbones, lips, chin) and a slit between the lips whose
lower edge is a separate row of vertices, so the mouth can open. A viseme is a few numbers
(`MouthShape`): jaw rotation about the temporomandibular axis, lip rounding (corners in, lips
forward), spreading (corners out), upper-lip raise, lower-lip tuck (FF) and a tongue offset.
The mouth interior (teeth rows, tongue, a dark cavity) sits behind the lips; the lower teeth,
the tongue and the floor of the cavity ride with the jaw. The albedo is procedural (seeded value
noise, lips, brows, eyes, hair) and its creases depend on the shape: the nasolabial folds and
the mouth-corner creases deepen with spreading and jaw opening, fine lip lines appear when the
lips round, so that blending textures (PAPER.md step 5) visibly matters.

This is a different person from the generic template (stages/generic_face.py): its own head
shape parameters (`HeadShape`: a superellipse head rather than the template's height field),
proportions and topology; fitting has to find this shape. Measured against the template after
a least-squares similarity alignment on iBUG points 17-67: 4.7 mm rms landmark residual and a
3.9 mm median skin-to-skin gap over the face; relative to the interocular width its eyes are
16 % narrower, its nose 9 % narrower, 9 % longer and 20 % less prominent, its lower face
(nose to chin) 8 % longer (tests/studio/test_subject.py checks this).
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from visemesh.registration.generic_face import CAVITY, LOWER_TEETH, SKIN, TONGUE, UPPER_TEETH
from visemesh.speech.visemes import INVENTORIES

# Where the head sits in the scanner frame: its centre 0.58 m in front of the scanner, so the
# cheeks are near z = -0.49 and the nose tip near -0.47.
HEAD_CENTRE_M = np.array([0.0, 0.0, -0.58])

# The texture's bottom strip holds the mouth interior; the skin fills v in [SKIN_V0, 1].
SKIN_V0 = 0.125
PART_UV = {UPPER_TEETH: (0.125, 0.0625), LOWER_TEETH: (0.375, 0.0625),
           TONGUE: (0.625, 0.0625), CAVITY: (0.875, 0.0625)}
PART_ALBEDO = {UPPER_TEETH: (0.62, 0.58, 0.48), LOWER_TEETH: (0.60, 0.56, 0.46),
               TONGUE: (0.50, 0.19, 0.19), CAVITY: (0.035, 0.012, 0.012)}


@dataclass(frozen=True)
class HeadShape:
    """This subject's proportions, metres (local frame: head centre at 0, face toward +z)."""

    half_width: float = 0.074
    half_depth: float = 0.096
    top: float = 0.122              # crown above the centre
    bottom: float = 0.112           # underside of the chin below the centre
    squareness: float = 2.6         # superellipse exponent of the horizontal section
    mouth_y: float = -0.060
    mouth_half_width: float = 0.024
    eye_y: float = 0.012
    eye_x: float = 0.033
    nose_tip: float = 0.024         # protrusion of the nose tip
    chin_y: float = -0.093
    hairline_y: float = 0.070


@dataclass(frozen=True)
class MouthShape:
    """One viseme's mouth: jaw in radians, the rest dimensionless 0..1 or metres."""

    jaw_rad: float = 0.0
    round: float = 0.0
    spread: float = 0.0
    upper_raise_m: float = 0.0
    lower_tuck: float = 0.0          # FF: lower lip up and back under the upper teeth
    press: float = 0.0               # PP: lips pressed together
    tongue_m: tuple[float, float] = (0.0, 0.0)   # tongue offset (up, forward)


# The OVR/MPEG-4 visemes: jaw opening, rounding and spreading after the usual descriptions
# (e.g. the Oculus viseme reference images); sil is the neutral, relaxed, closed mouth.
MOUTH_SHAPES: dict[str, MouthShape] = {
    "sil": MouthShape(),
    "PP": MouthShape(press=1.0),
    "FF": MouthShape(jaw_rad=0.05, lower_tuck=1.0, upper_raise_m=0.0015),
    "TH": MouthShape(jaw_rad=0.09, spread=0.2, tongue_m=(0.004, 0.016)),
    "DD": MouthShape(jaw_rad=0.10, spread=0.3, tongue_m=(0.006, 0.004)),
    "kk": MouthShape(jaw_rad=0.12, spread=0.25, tongue_m=(0.004, -0.004)),
    "CH": MouthShape(jaw_rad=0.08, round=0.55, upper_raise_m=0.002),
    "SS": MouthShape(jaw_rad=0.04, spread=0.65, upper_raise_m=0.002),
    "nn": MouthShape(jaw_rad=0.08, spread=0.15, tongue_m=(0.006, 0.002)),
    "RR": MouthShape(jaw_rad=0.08, round=0.5),
    "aa": MouthShape(jaw_rad=0.22, spread=0.2, upper_raise_m=0.002),
    "E": MouthShape(jaw_rad=0.14, spread=0.85, upper_raise_m=0.003),
    "ih": MouthShape(jaw_rad=0.10, spread=0.6, upper_raise_m=0.0015),
    "oh": MouthShape(jaw_rad=0.18, round=0.75),
    "ou": MouthShape(jaw_rad=0.07, round=1.0),
}
assert tuple(MOUTH_SHAPES) == INVENTORIES["mpeg4"]

SHAPE = HeadShape()
GRID_U, GRID_V = 241, 201            # skin grid; odd, so the middle row is the mouth line
JAW_PIVOT = np.array([0.0, -0.004, 0.006])   # temporomandibular axis, local (y, z used)


def mouth_shape(viseme: str) -> MouthShape:
    """The mouth shape of a viseme of the default inventory; KeyError names the valid ones."""
    try:
        return MOUTH_SHAPES[viseme]
    except KeyError:
        raise KeyError(f"no mouth shape for viseme {viseme!r}; the subject has "
                       f"{', '.join(MOUTH_SHAPES)}") from None


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _gauss(x: np.ndarray, y: np.ndarray, cx: float, cy: float, sx: float, sy: float) -> np.ndarray:
    return np.exp(-0.5 * (((x - cx) / sx) ** 2 + ((y - cy) / sy) ** 2))


# ---------------------------------------------------------------------------------------------
# The skin surface at rest, as a function of its parameters

def _angles(s: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grid parameters (s in [-1, 1] around, t in [0, 1] up) -> azimuth and latitude, radians.

    Cubic maps put most samples on the face: about 3x the density at the front and at the
    mouth line, where the lips need millimetre resolution.
    """
    phi = np.pi * (0.32 * s + 0.68 * s ** 3)
    lat_mouth = np.arcsin(SHAPE.mouth_y / SHAPE.bottom)
    tp = 2 * t - 1
    reach = np.where(tp >= 0, 1.50 - lat_mouth, lat_mouth + 1.45)
    lat = lat_mouth + reach * (0.4 * tp + 0.6 * tp ** 3)
    return phi, lat


def _rest_skin(phi: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """Rest position of skin points, local frame (head centre at 0), (..., 3) metres."""
    sh = SHAPE
    e = 2.0 / sh.squareness
    c, s = np.cos(phi), np.sin(phi)
    cl = np.cos(lat)
    # Superellipse horizontally; the lower face narrows toward the chin.
    narrow = 1.0 - 0.22 * _smoothstep(-0.1, -1.1, lat)
    x = sh.half_width * narrow * np.sign(s) * np.abs(s) ** e * cl
    z = sh.half_depth * np.sign(c) * np.abs(c) ** e * cl
    # Crown and chin radii differ; blend them smoothly so the surface has no crease at lat 0.
    y = (sh.bottom + (sh.top - sh.bottom) * _smoothstep(-0.5, 0.5, lat)) * np.sin(lat)
    front = _smoothstep(0.15, 0.55, c) * _smoothstep(-1.35, -1.1, lat)
    z = z + front * _features(x, y)
    return np.stack([x, y, z], axis=-1)


def _features(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Forward offsets (metres) of the face features at front coordinates (x, y)."""
    sh = SHAPE
    nose_profile = np.interp(y, [-0.048, -0.041, -0.030, -0.005, 0.018, 0.030],
                             [0.0, 0.010, sh.nose_tip, 0.013, 0.006, 0.0])
    nose_width = np.interp(y, [-0.045, -0.030, 0.0, 0.03], [0.011, 0.010, 0.007, 0.007])
    dz = nose_profile * np.exp(-0.5 * (x / nose_width) ** 2)
    for sx in (-1, 1):
        dz += 0.005 * _gauss(x, y, sx * 0.015, -0.037, 0.006, 0.005)       # nose wings
        dz -= 0.009 * _gauss(x, y, sx * sh.eye_x, sh.eye_y, 0.014, 0.010)  # eye sockets
        dz += 0.005 * _gauss(x, y, sx * sh.eye_x, sh.eye_y, 0.008, 0.006)  # eyeballs
        dz += 0.004 * _gauss(x, y, sx * 0.030, 0.032, 0.018, 0.006)        # brow ridges
        dz += 0.006 * _gauss(x, y, sx * 0.046, -0.012, 0.014, 0.014)       # cheekbones
    m = sh.mouth_y
    dz += 0.0065 * _gauss(x, y, 0.0, m + 0.005, 0.020, 0.0045)              # upper lip
    dz += 0.0060 * _gauss(x, y, 0.0, m - 0.007, 0.017, 0.0050)              # lower lip
    dz -= 0.0030 * _gauss(x, y, 0.0, m - 0.018, 0.020, 0.004)               # labiomental fold
    dz += 0.0090 * _gauss(x, y, 0.0, sh.chin_y, 0.016, 0.011)               # chin
    return dz


# ---------------------------------------------------------------------------------------------
# The mesh

@dataclass(frozen=True)
class Mesh:
    """A ground-truth mesh, scanner frame.

    vertices : (n, 3) float64 metres.   faces : (m, 3) int32.   uv : (n, 2) float32 in [0, 1],
    v up.   part : (n,) uint8 part codes (the template's: `visemesh.registration.generic_face.SKIN`, ...).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    part: np.ndarray


@lru_cache(maxsize=1)
def _topology() -> dict:
    """The skin grid, its lip slit and the interior parts: everything but the positions."""
    nu, nv = GRID_U, GRID_V
    s = np.linspace(-1, 1, nu)
    t = np.linspace(0, 1, nv)
    S, T = np.meshgrid(s, t)                          # (nv, nu), row j = height
    phi, lat = _angles(S, T)
    rest = _rest_skin(phi, lat)
    index = np.arange(nu * nv).reshape(nv, nu)
    jm = nv // 2
    slit_cols = np.flatnonzero((np.abs(rest[jm, :, 0]) < SHAPE.mouth_half_width)
                               & (np.cos(phi[jm]) > 0))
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
    return {"rest": rest_all, "faces": np.concatenate(fcs).astype(np.int32),
            "uv": np.concatenate(uvs).astype(np.float32), "part": np.concatenate(codes),
            "is_lower": np.r_[is_lower, np.zeros(len(rest_all) - n_skin, bool)],
            "is_upper_slit": np.r_[is_upper_slit, np.zeros(len(rest_all) - n_skin, bool)]}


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
            z = z0 - x ** 2 / 0.05                   # the dental arch curves back
            return np.stack([x, y_bottom + b * (y_top - y_bottom), z], 1)
        return point

    # Upper incisors end 2.5 mm below the lip line, hidden by the closed lower lip; the lower
    # row sits behind them (overbite).
    for code, pt in ((UPPER_TEETH, arch(z_lip - 0.0075, m + 0.007, m - 0.0025)),
                     (LOWER_TEETH, arch(z_lip - 0.0095, m - 0.0015, m - 0.011))):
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
        ang = (a - 0.5) * np.pi * 0.95              # around, left to right
        el = (b - 0.5) * np.pi * 0.9                 # bottom to top
        x = 0.026 * np.sin(ang) * np.cos(el)
        y = m - 0.003 + 0.013 * np.sin(el)
        z = z_lip - 0.018 - 0.040 * np.cos(ang) * np.cos(el)
        return np.stack([x, y, z], 1)

    v, f = _sheet(25, 19, cavity)
    out.append((v, f, _part_uv(CAVITY, len(v)), np.full(len(v), CAVITY, np.uint8)))
    return out


def _part_uv(code: int, n: int) -> np.ndarray:
    return np.tile(np.array(PART_UV[code], np.float64), (n, 1))


def _deform(rest: np.ndarray, shape: MouthShape, topo: dict) -> np.ndarray:
    """Apply a mouth shape to rest positions (local frame)."""
    sh = SHAPE
    x, y, z = rest[:, 0].copy(), rest[:, 1].copy(), rest[:, 2].copy()
    part = topo["part"]
    skin = part == SKIN
    front = z > 0.02
    m, xc = sh.mouth_y, sh.mouth_half_width
    lips = _gauss(x, y, 0.0, m, 0.030, 0.014) * front * skin
    lens = np.sqrt(np.clip(1 - (x / xc) ** 2, 0, 1))
    lower = topo["is_lower"]
    upper_side = skin & (y >= m) & ~lower
    # Lip shapes: corners in and lips forward (rounding), corners out and back (spreading).
    dx = x * (0.30 * shape.spread - 0.38 * shape.round) * _gauss(x, y, 0, m, 0.030, 0.012) * front
    dz = (0.009 * shape.round - 0.002 * shape.spread - 0.0025 * shape.press) * lips
    dy = shape.upper_raise_m * lens * _gauss(x, y, 0, m, 0.05, 0.007) * upper_side
    tuck = shape.lower_tuck * lens * lower
    # FF: the lower lip's edge rides up and back behind the upper lip's edge.
    near_lower = skin & (y < m + 1e-9) & front
    tuck_field = shape.lower_tuck * _gauss(x, y, 0, m - 0.004, 0.022, 0.006) * near_lower
    dy += 0.002 * tuck_field + 0.001 * tuck
    dz -= 0.007 * tuck_field
    x, y, z = x + dx, y + dy, z + dz
    # Jaw: the lower face, lower teeth, tongue and the cavity's floor rotate about the TMJ axis.
    w = np.zeros(len(rest))
    below = skin & ((y < m) | lower) & front
    v_ramp = _smoothstep(m, m - 0.028, rest[:, 1])
    lateral = _smoothstep(0.075, 0.045, np.abs(rest[:, 0]))
    # Below the mouth line the lip's edge leads (lens across the slit) and the chin follows.
    w_skin = np.maximum(lens, v_ramp) * lateral
    w[below] = w_skin[below]
    w[part == LOWER_TEETH] = 1.0
    w[part == TONGUE] = 1.0
    cav = part == CAVITY
    w[cav] = _smoothstep(m + 0.004, m - 0.008, rest[cav, 1])
    ang = shape.jaw_rad * w
    py, pz = JAW_PIVOT[1], JAW_PIVOT[2]
    ry, rz = y - py, z - pz
    ca, sa = np.cos(ang), np.sin(ang)
    y = py + ry * ca - rz * sa
    z = pz + ry * sa + rz * ca
    tng = part == TONGUE
    y[tng] += shape.tongue_m[0]
    z[tng] += shape.tongue_m[1]
    return np.stack([x, y, z], 1)


@lru_cache(maxsize=16)
def mesh(viseme: str) -> Mesh:
    """The ground-truth mesh of one viseme (scanner frame, metres); same topology for all."""
    topo = _topology()
    local = _deform(topo["rest"], mouth_shape(viseme), topo)
    return Mesh(vertices=local + HEAD_CENTRE_M, faces=topo["faces"], uv=topo["uv"],
                part=topo["part"])


# ---------------------------------------------------------------------------------------------
# Landmarks

def _landmark_targets() -> list[tuple[float, float, str]]:
    """iBUG-68 points as rest front coordinates (x, y) and which vertices may carry them.

    The subject's right is -x (the scanner's left), as in the iBUG images.
    """
    sh = SHAPE
    # 0-16 jaw line, from the right ear (-x) round the chin to the left.
    pts = [(-0.066 * np.cos(np.pi * k / 16.0), -0.004 - 0.092 * np.sin(np.pi * k / 16.0), "front")
           for k in range(17)]
    for side in (-1, 1):                                  # 17-21 right brow, 22-26 left brow
        xs = np.linspace(0.050, 0.014, 5) if side < 0 else np.linspace(0.014, 0.050, 5)
        for xv in xs:
            pts.append((side * xv, 0.030 + 0.006 * np.sin(np.pi * (xv - 0.014) / 0.036),
                        "front"))
    for yv in (0.012, -0.003, -0.018, -0.032):           # 27-30 nose bridge to tip
        pts.append((0.0, yv, "front"))
    for xv in (-0.012, -0.006, 0.0, 0.006, 0.012):       # 31-35 nostril base
        pts.append((xv, -0.041, "front"))
    for side in (-1, 1):                                  # 36-41 right eye, 42-47 left eye
        cx = side * sh.eye_x
        # Both eyes run left to right across the upper lid, back along the lower one.
        ring = [(-1, 0), (-0.4, 1), (0.4, 1), (1, 0), (0.4, -1), (-0.4, -1)]
        for rx, ry in ring:
            pts.append((cx + rx * 0.011, sh.eye_y + ry * 0.004, "front"))
    m, xc = sh.mouth_y, sh.mouth_half_width
    outer = [(-1.0, 0.0), (-0.6, 0.7), (-0.25, 1.0), (0.0, 0.9), (0.25, 1.0), (0.6, 0.7),
             (1.0, 0.0), (0.6, -0.8), (0.3, -1.0), (0.0, -1.0), (-0.3, -1.0), (-0.6, -0.8)]
    for rx, ry in outer:                                  # 48-59 outer lips
        pts.append((rx * xc, m + (0.009 if ry > 0 else 0.011) * ry, "front"))
    inner = [(-0.9, "corner"), (-0.4, "upper"), (0.0, "upper"), (0.4, "upper"), (0.9, "corner"),
             (0.4, "lower"), (0.0, "lower"), (-0.4, "lower")]
    for rx, which in inner:                               # 60-67 inner lips
        pts.append((rx * xc, m, which))
    return pts


@lru_cache(maxsize=1)
def landmark_vertices() -> np.ndarray:
    """(68,) int64: the GT mesh vertex carrying each iBUG-68 landmark (same for every viseme)."""
    topo = _topology()
    rest = topo["rest"]
    skin = topo["part"] == SKIN
    front = skin & (rest[:, 2] > 0.03) & ~topo["is_lower"]
    upper = topo["is_upper_slit"]
    lower = topo["is_lower"]
    out = []
    for x, y, which in _landmark_targets():
        pool = {"front": front, "upper": upper, "lower": lower, "corner": upper}[which]
        cand = np.flatnonzero(pool)
        d = (rest[cand, 0] - x) ** 2 + (rest[cand, 1] - y) ** 2
        if which == "front":
            d = d - 1e-6 * rest[cand, 2]                   # ties: the outermost surface
        out.append(cand[np.argmin(d)])
    return np.array(out, np.int64)


def landmarks(viseme: str) -> np.ndarray:
    """(68, 3) float64: iBUG-68 landmark positions of a viseme, scanner frame, metres."""
    return mesh(viseme).vertices[landmark_vertices()]


def landmarks_json(viseme: str, noise_m: float = 0.0, seed: int = 0) -> dict:
    """The landmarks contract's JSON ({"scheme": "ibug68", "points": {...}}), optionally noisy
    (as if picked by hand); only points the scanner can see are included."""
    pts = landmarks(viseme)
    rng = np.random.default_rng([seed, zlib.crc32(viseme.encode())])
    pts = pts + rng.normal(0.0, noise_m, pts.shape) if noise_m > 0 else pts
    return {"scheme": "ibug68",
            "points": {str(i): [round(float(c), 6) for c in p] for i, p in enumerate(pts)}}


# ---------------------------------------------------------------------------------------------
# Albedo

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
    v = (grid[ib, ia] * (1 - ta) * (1 - tb) + grid[ib, ja] * ta * (1 - tb)
         + grid[jb, ia] * (1 - ta) * tb + grid[jb, ja] * ta * tb)
    return 2 * v - 1


def _curve_distance(x: np.ndarray, y: np.ndarray, p0, p1, p2, n: int = 40) -> np.ndarray:
    """Distance (metres) from points to a quadratic Bezier curve, sampled at n points."""
    tt = np.linspace(0, 1, n)
    cx = (1 - tt) ** 2 * p0[0] + 2 * (1 - tt) * tt * p1[0] + tt ** 2 * p2[0]
    cy = (1 - tt) ** 2 * p0[1] + 2 * (1 - tt) * tt * p1[1] + tt ** 2 * p2[1]
    d = np.full(x.shape, np.inf)
    for qx, qy in zip(cx, cy):
        d = np.minimum(d, (x - qx) ** 2 + (y - qy) ** 2)
    return np.sqrt(d)


def crease_depth(viseme: str) -> dict[str, float]:
    """How dark (0..1) the shape-dependent creases are for a viseme."""
    s = mouth_shape(viseme)
    open_ = min(s.jaw_rad / 0.22, 1.0)
    return {"nasolabial": 0.10 + 0.45 * s.spread + 0.12 * open_,
            "corner": 0.04 + 0.55 * s.spread + 0.10 * open_,
            "lip_lines": 0.45 * s.round}


def skin_albedo(s: np.ndarray, t: np.ndarray, viseme: str) -> np.ndarray:
    """Linear Rec.709 albedo of skin at grid parameters (s, t): (..., 3) float64 in [0, 1]."""
    phi, lat = _angles(s, t)
    rest = _rest_skin(phi, lat)
    x, y = rest[..., 0], rest[..., 1]
    frontness = np.cos(phi)
    front = _smoothstep(0.0, 0.4, frontness)
    a, b = phi * 0.085, lat * 0.117                   # ~ arc length on the head, metres
    sh = SHAPE
    rgb = np.empty(x.shape + (3,))
    rgb[...] = (0.54, 0.33, 0.245)
    blotch = _value_noise(a, b, 0.009, _NOISE_SEED)
    pores = _value_noise(a + 3.1, b + 1.7, 0.0016, _NOISE_SEED + 1)
    rgb *= (1 + 0.07 * blotch + 0.05 * pores)[..., None]
    for sx in (-1, 1):
        blush = _gauss(x, y, sx * 0.045, -0.025, 0.018, 0.016) * front
        rgb *= (1 + blush[..., None] * np.array([0.10, -0.06, -0.05]))
    # Hair: above the hairline at the front, everywhere behind the ears and on top.
    hair = np.maximum(_smoothstep(sh.hairline_y - 0.004, sh.hairline_y + 0.006, y),
                      _smoothstep(-0.1, -0.45, frontness) * _smoothstep(-0.06, -0.03, y))
    strands = 1 + 0.35 * _value_noise(a * 6.0, b * 0.6, 0.003, _NOISE_SEED + 2)
    hair_rgb = np.stack([0.055 * strands, 0.036 * strands, 0.024 * strands], -1)
    # Brows: arcs above the eyes.
    brow = np.zeros_like(x)
    for sx in (-1, 1):
        xx = sx * x - 0.014
        arc_y = 0.030 + 0.006 * np.sin(np.pi * np.clip(xx / 0.036, 0, 1))
        brow = np.maximum(brow, _smoothstep(0.0035, 0.0015, np.abs(y - arc_y))
                          * _smoothstep(-0.002, 0.003, xx) * _smoothstep(0.040, 0.034, xx))
    brow *= front * (0.8 + 0.2 * strands)
    rgb = rgb * (1 - brow[..., None]) + brow[..., None] * np.array([0.05, 0.033, 0.022])
    # Eyes: sclera, iris, pupil painted on the eyeball bulge.
    for sx in (-1, 1):
        ex, ey = (x - sx * sh.eye_x) / 0.011, (y - sh.eye_y) / 0.0045
        sclera = _smoothstep(1.05, 0.9, np.hypot(ex, ey)) * front
        rr = np.hypot(x - sx * sh.eye_x, y - sh.eye_y)
        iris = _smoothstep(0.0058, 0.0052, rr) * sclera
        pupil = _smoothstep(0.0022, 0.0018, rr) * sclera
        rgb = rgb * (1 - sclera[..., None]) + sclera[..., None] * np.array([0.66, 0.62, 0.58])
        rgb = rgb * (1 - iris[..., None]) + iris[..., None] * np.array([0.10, 0.07, 0.04])
        rgb = rgb * (1 - pupil[..., None]) + pupil[..., None] * 0.01
    # Lips: redder and darker, with soft edges.
    m, xc = sh.mouth_y, sh.mouth_half_width + 0.002
    prof = np.sqrt(np.clip(1 - (x / xc) ** 2, 0, 1))
    top_edge, bottom_edge = m + 0.0095 * prof, m - 0.0115 * prof
    lip = (_smoothstep(0.0012, -0.0006, y - top_edge) * _smoothstep(-0.0012, 0.0006, y - bottom_edge)
           * (prof > 0) * front)
    rgb = rgb * (1 - lip[..., None]) + lip[..., None] * np.array([0.40, 0.13, 0.12]) * \
        (1 + 0.05 * pores[..., None])
    # Shape-dependent creases (PAPER.md step 5: the detail blending geometry alone loses).
    depth = crease_depth(viseme)
    dark = np.zeros_like(x)
    for sx in (-1, 1):
        d = _curve_distance(x, y, (sx * 0.016, -0.036), (sx * 0.036, -0.048),
                            (sx * 0.038, -0.079))
        dark += depth["nasolabial"] * np.exp(-0.5 * (d / 0.0011) ** 2)
        d = _curve_distance(x, y, (sx * (xc + 0.0005), m), (sx * (xc + 0.005), m - 0.002),
                            (sx * (xc + 0.008), m - 0.012))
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
    w = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1 / 3, 1 / 3, 1 / 3],
                  [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])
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


# ---------------------------------------------------------------------------------------------
# What the range finder sees

@dataclass(frozen=True)
class ScannerGrid:
    """The range finder's own pinhole grid: pixel (col, row) looks along
    ((col - cx) / fx, -(row - cy) / fy, -1) from the origin; depth is along -z, metres."""

    width: int = 256
    height: int = 304
    fx: float = 500.0
    fy: float = 500.0

    @property
    def cx(self) -> float:
        return (self.width - 1) / 2

    @property
    def cy(self) -> float:
        return (self.height - 1) / 2


def range_image(viseme: str, grid: ScannerGrid = ScannerGrid(), noise_m: float = 0.0002,
                outlier_fraction: float = 0.01, holes: int = 6, seed: int = 0) -> np.ndarray:
    """Depth (height, width) float64 in metres along -z as the range finder measures it; 0 = no
    return. Gaussian depth noise, ~1 % outliers (flying pixels), small holes and no return at
    grazing angles. Deterministic for a viseme and seed."""
    from studio.raster import rasterise
    g = mesh(viseme)
    v = g.vertices
    d = -v[:, 2]
    pix = np.stack([grid.cx + grid.fx * v[:, 0] / d, grid.cy - grid.fy * v[:, 1] / d], 1)
    r = rasterise(pix, d, g.faces, grid.width, grid.height)
    covered = r.face >= 0
    depth = np.zeros((grid.height, grid.width))
    pts = r.interpolate(g.faces, v)
    depth[covered] = -pts[covered, 2]
    # No return where the surface is seen edge-on (|cos| < 0.12).
    tri = g.vertices[g.faces[r.face[covered]]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-30
    view = pts[covered] / np.linalg.norm(pts[covered], axis=1, keepdims=True)
    grazing = np.abs(np.einsum("ij,ij->i", n, view)) < 0.12
    vals = depth[covered]
    vals[grazing] = 0.0
    depth[covered] = vals
    rng = np.random.default_rng([seed, zlib.crc32(viseme.encode())])
    valid = depth > 0
    depth[valid] += rng.normal(0.0, noise_m, int(valid.sum()))
    rows, cols = np.nonzero(valid)
    n_out = int(round(outlier_fraction * len(rows)))
    pick = rng.choice(len(rows), n_out, replace=False)
    depth[rows[pick], cols[pick]] += rng.choice([-1, 1], n_out) * rng.uniform(0.004, 0.04, n_out)
    yy, xx = np.mgrid[0:grid.height, 0:grid.width]
    for _ in range(holes):
        k = rng.integers(len(rows))
        radius = rng.uniform(1.0, 3.0)
        depth[(yy - rows[k]) ** 2 + (xx - cols[k]) ** 2 <= radius ** 2] = 0.0
    return depth
