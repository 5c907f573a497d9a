"""The built-in generic face: a procedural triangle mesh with iBUG-68 landmarks and a mouth.

This is the paper's *generic wireframe*: one mesh, the same for every person, that `fit` deforms
onto each scan. It is made here from a few analytic shape terms (no data file ships with it):

* skin: a height field z(x, y) over a frontal face oval (forehead to chin, cheek to cheek),
  sampled on a tensor grid that is finer around the mouth (lips carry most of the error budget),
  split into triangles, with a slit between the lips (the *lip opening*) whose two edges are
  the inner-lip contour, so that the mouth can open;
* upper teeth, lower teeth: swept arches behind the lips;
* tongue: a flattened half-ellipsoid on the floor of the mouth;
* cavity: a pouch whose rim *is* the inner-lip contour (shared vertices) and which closes behind
  the teeth, so an open mouth shows a dark inside rather than the back of the head.

Frame: metres, +y up, +z out of the face (the face looks toward +z), origin near the nose tip
base; the subject's right is -x (iBUG point 0, the right jaw, has x < 0).
"""

from __future__ import annotations

import numpy as np

# Part codes (the template contract, docs/design.md).
SKIN, UPPER_TEETH, LOWER_TEETH, TONGUE, CAVITY = 0, 1, 2, 3, 4
PART_NAMES = {
    SKIN: "skin",
    UPPER_TEETH: "upper_teeth",
    LOWER_TEETH: "lower_teeth",
    TONGUE: "tongue",
    CAVITY: "cavity",
}

MM = 1e-3
MOUTH_Y_MM = -30.0  # the lip line
# ICT-FaceKit's neutral head (a model built from real scans): its upper incisors' front lies
# 5.2 mm behind the upper inner lip's midpoint (iBUG 62). The generic face had them 1.5 mm in
# front of it, and every viseme whose scan saw no teeth (rounded or closed lips) kept them there.
INCISORS_BEHIND_LIP_MM = 5.2
MOUTH_INNER_X_MM = 22.0  # half-length of the lip opening (inner corners)


def _jaw_point(i: int) -> tuple[float, float]:
    """Jaw-line point i (0 right ear level .. 8 chin .. 16 left), on the face oval, inset 4 %."""
    t = (i - 8) / 8.0
    y = 28.0 - 104.0 * (1.0 - abs(t) ** 1.5)
    yc = -5.0
    if y > yc:
        a, b = 74.0, 95.0
    else:
        a, b = 74.0 - 18.0 * min(max((yc - y) / 78.0, 0.0), 1.0) ** 1.5, 78.0
    x = a * np.sqrt(max(1.0 - ((y - yc) / b) ** 2, 0.0)) * 0.96
    return (float(np.sign(t) * x), float(y))


# iBUG-68 positions in the frontal (x, y) plane, millimetres. Lips 61-63 lie on the upper edge
# of the slit and 65-67 on the lower edge; `generic_face` picks the vertex on the right side.
LANDMARKS_XY_MM: dict[int, tuple[float, float]] = {
    **{i: _jaw_point(i) for i in range(17)},
    17: (-55, 52),
    18: (-46, 57),
    19: (-36, 59),
    20: (-25, 58),
    21: (-13, 55),
    22: (13, 55),
    23: (25, 58),
    24: (36, 59),
    25: (46, 57),
    26: (55, 52),
    27: (0, 38),
    28: (0, 26),
    29: (0, 14),
    30: (0, 2),
    31: (-14, -8),
    32: (-7, -10),
    33: (0, -11),
    34: (7, -10),
    35: (14, -8),
    36: (-45, 40),
    37: (-38, 44),
    38: (-27, 44),
    39: (-18, 40),
    40: (-27, 37),
    41: (-38, 37),
    42: (18, 40),
    43: (27, 44),
    44: (38, 44),
    45: (45, 40),
    46: (38, 37),
    47: (27, 37),
    48: (-25, -30),
    49: (-17, -24),
    50: (-7, -21),
    51: (0, -22),
    52: (7, -21),
    53: (17, -24),
    54: (25, -30),
    55: (17, -37),
    56: (7, -40),
    57: (0, -41),
    58: (-7, -40),
    59: (-17, -37),
    60: (-22, -30),
    61: (-10, -30),
    62: (0, -30),
    63: (10, -30),
    64: (22, -30),
    65: (10, -30),
    66: (0, -30),
    67: (-10, -30),
}
LOWER_INNER_LIP = (65, 66, 67)


def _graded(
    lo: float, hi: float, fine_lo: float, fine_hi: float, h_fine: float, h_coarse: float
) -> np.ndarray:
    """Sorted coordinates: uniform step h_fine in [fine_lo, fine_hi], growing to h_coarse outside."""
    fine = np.arange(fine_lo, fine_hi + h_fine / 2, h_fine)
    out = [fine]
    for start, end, sign in ((fine_hi, hi, 1.0), (fine_lo, lo, -1.0)):
        x, h, side = start, h_fine, []
        while sign * (end - x) > 1e-9:
            h = min(h * 1.25, h_coarse)
            x = x + sign * h
            side.append(min(x, end) if sign > 0 else max(x, end))
        out.append(np.array(side))
    return np.unique(np.round(np.concatenate(out), 6))


def _bump(x: np.ndarray, y: np.ndarray, cx: float, cy: float, sx: float, sy: float) -> np.ndarray:
    return np.exp(-(((x - cx) / sx) ** 2) - ((y - cy) / sy) ** 2)


def skin_height_mm(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Depth z (mm, +z out of the face) of the generic skin at frontal position (x, y) mm."""
    r = 88.0
    z = np.sqrt(np.maximum(r * r - x * x, 0.0)) - r  # cheek-to-cheek curve
    z -= np.where(y > 20, (y - 20) ** 2 / 260.0, 0.0)  # forehead slopes back
    z -= np.where(y < -20, (y + 20) ** 2 / 230.0, 0.0)  # chin and jaw slope back
    # Nose: a ridge from the nasion to the tip, widening toward the nostrils.
    t = np.clip((38.0 - y) / 38.0, 0.0, 1.0)  # 0 nasion .. 1 tip
    height = 6.0 + 16.0 * t**1.4
    width = 7.0 + 9.0 * t**2
    below = np.clip((y - 2.0) / 11.0 + 1.0, 0.0, 1.0)  # tip -> subnasale
    z += (
        np.where(y <= 38, height, 6.0 * np.exp(-(((y - 38.0) / 10.0) ** 2)))
        * np.exp(-((x / width) ** 2))
        * np.where(y < 2.0, below**2, 1.0)
        * (y > -12)
    )
    z += 5.0 * _bump(x, y, 0, -3, 16, 7) * (y > -12)  # nostril wings
    z -= 9.0 * (_bump(x, y, -32, 40, 16, 10) + _bump(x, y, 32, 40, 16, 10))  # eye sockets
    z += 4.0 * (_bump(x, y, -30, 55, 22, 6) + _bump(x, y, 30, 55, 22, 6))  # brow ridges
    z += 4.0 * (_bump(x, y, -42, 8, 16, 16) + _bump(x, y, 42, 8, 16, 16))  # cheekbones
    z += 6.0 * _bump(x, y, 0, -18, 20, 10)  # upper-lip / maxilla
    z += 5.0 * _bump(x, y, 0, -26, 20, 4.0)  # upper lip red
    z += 4.5 * _bump(x, y, 0, -35, 19, 4.5)  # lower lip red
    z -= 3.0 * _bump(x, y, 0, -47, 18, 4.5)  # mentolabial sulcus
    z += 6.0 * _bump(x, y, 0, -60, 16, 9)  # chin
    return z


def _face_outline(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """True inside the face oval (an egg, wider at the cheeks than at the chin)."""
    yc = -5.0
    b = np.where(y > yc, 95.0, 78.0)
    a = np.where(y > yc, 74.0, 74.0 - 18.0 * np.clip((yc - y) / 78.0, 0, 1) ** 1.5)
    return ((x / a) ** 2 + ((y - yc) / b) ** 2) <= 1.0


def _smooth_outline(
    verts: np.ndarray, tri: np.ndarray, keep: set, iterations: int = 15, step: float = 0.5
) -> None:
    """In place: Laplacian smoothing of the mesh's outer rim along itself (verts (n, 3) mm).

    A pass is undone where it would flip a triangle seen from +z, so the rim stays a simple
    curve. Vertices in `keep` (the lip slit) do not move."""
    e = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    u, c = np.unique(e, axis=0, return_counts=True)
    rim = u[c == 1]
    rim = rim[[a not in keep and b not in keep for a, b in rim]]
    nbr: dict[int, list[int]] = {}
    for a, b in rim:
        nbr.setdefault(int(a), []).append(int(b))
        nbr.setdefault(int(b), []).append(int(a))
    ids = np.array(sorted(k for k, v in nbr.items() if len(v) == 2), np.int64)
    if len(ids) == 0:
        return
    pairs = np.array([nbr[int(i)] for i in ids], np.int64)

    def signed_area(v):
        a, b, cc = v[tri[:, 0], :2], v[tri[:, 1], :2], v[tri[:, 2], :2]
        return (b[:, 0] - a[:, 0]) * (cc[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (
            cc[:, 0] - a[:, 0]
        )

    sign = np.sign(signed_area(verts))
    for _ in range(iterations):
        new = verts.copy()
        new[ids, :2] += step * (verts[pairs, :2].mean(axis=1) - verts[ids, :2])
        bad = np.sign(signed_area(new)) != sign
        if bad.any():
            back = np.isin(ids, tri[bad].ravel())
            new[ids[back], :2] = verts[ids[back], :2]
        verts[:] = new
    verts[ids, 2] = skin_height_mm(verts[ids, 0], verts[ids, 1])


def _skin(h_fine_mm: float, h_coarse_mm: float):
    xs = _graded(-76, 76, -36, 36, h_fine_mm, h_coarse_mm)
    xs = np.unique(np.round(np.concatenate([xs, [0.0]]), 6))
    ys = _graded(
        -84, 91, MOUTH_Y_MM - 16 * h_fine_mm, MOUTH_Y_MM + 18 * h_fine_mm, h_fine_mm, h_coarse_mm
    )
    if not np.any(np.isclose(ys, MOUTH_Y_MM)):
        raise AssertionError("the grid must contain the lip line")
    gx, gy = np.meshgrid(xs, ys, indexing="ij")  # (nx, ny)
    inside = _face_outline(gx, gy)
    nx, ny = gx.shape
    index = -np.ones((nx, ny), np.int64)
    index[inside] = np.arange(inside.sum())
    a, b = index[:-1, :-1], index[1:, :-1]  # quad corners, CCW seen from +z
    c, d = index[1:, 1:], index[:-1, 1:]
    keep = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    # The lip slit: grid vertices strictly between the inner corners on the lip line get a
    # second copy, used by the quads just below the line, so the two lips are separate.
    jline = int(np.argmin(np.abs(ys - MOUTH_Y_MM)))
    slit_i = np.where(np.abs(xs) < MOUTH_INNER_X_MM - 1e-6)[0]
    n_base = int(inside.sum())
    lower = index.copy()
    lower[slit_i, jline] = n_base + np.arange(len(slit_i))
    # quads whose top edge (j+1) lies on the lip line are below the slit
    below = np.zeros_like(keep)
    below[:, jline - 1] = True
    c2 = np.where(below, lower[1:, 1:], c)
    d2 = np.where(below, lower[:-1, 1:], d)
    quads = np.stack([a[keep], b[keep], c2[keep], d2[keep]], axis=1)
    # Split each quad along the diagonal that keeps the mesh symmetric about x = 0.
    qx = gx[:-1, :-1][keep]
    flip = qx < 0
    tri = np.concatenate(
        [
            np.where(flip[:, None], quads[:, [0, 1, 3]], quads[:, [0, 1, 2]]),
            np.where(flip[:, None], quads[:, [1, 2, 3]], quads[:, [0, 2, 3]]),
        ]
    )
    pts_xy = np.concatenate(
        [
            np.stack([gx[inside], gy[inside]], 1),
            np.stack([xs[slit_i], np.full(len(slit_i), ys[jline])], 1),
        ]
    )
    z = skin_height_mm(pts_xy[:, 0], pts_xy[:, 1])
    verts = np.column_stack([pts_xy, z])
    # Open the lips a little (the template's mouth is relaxed, 2 mm at the centre) and curl the
    # lip edges inward, as a closed mouth's red lips meet behind their most forward point.
    upper_ids = index[slit_i, jline]
    lower_ids = n_base + np.arange(len(slit_i))
    f = np.sqrt(np.clip(1.0 - (xs[slit_i] / MOUTH_INNER_X_MM) ** 2, 0.0, 1.0))
    verts[upper_ids, 1] += 1.0 * f
    verts[lower_ids, 1] -= 1.0 * f
    verts[upper_ids, 2] -= 2.5 * f
    verts[lower_ids, 2] -= 2.5 * f
    # Smooth the outline: the oval cut from the grid is a staircase, and a staircase rim renders
    # as a ragged border wherever the face's edge is seen. Rim vertices move toward the mean of
    # their two rim neighbours (in x, y; z from the height field), the interior stays.
    _smooth_outline(
        verts, tri, set(upper_ids.tolist()) | set((n_base + np.arange(len(slit_i))).tolist())
    )
    # Drop vertices no triangle uses (outline corners) and renumber.
    used = np.zeros(len(verts), bool)
    used[tri.ravel()] = True
    remap = -np.ones(len(verts), np.int64)
    remap[used] = np.arange(used.sum())
    return (verts[used], remap[tri], remap[upper_ids], remap[lower_ids], pts_xy[used])


def _sweep(path: np.ndarray, profile: np.ndarray, closed_profile: bool = True):
    """Sweep a 2D profile (k, 2) (offsets along the path's horizontal normal into the arch, and
    y) along a path (p, 3).

    Returns vertices (p*k, 3) and faces with outward-ish winding, plus end caps.
    """
    p, k = len(path), len(profile)
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    up = np.array([0.0, 1.0, 0.0])
    normal = np.cross(up, tangent)  # horizontal, into the arch (-z at its front)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    verts = (
        path[:, None, :]
        + profile[None, :, 0, None] * normal[:, None, :]
        + profile[None, :, 1, None] * up
    ).reshape(-1, 3)
    faces = []
    kk = k if closed_profile else k - 1
    for i in range(p - 1):
        for j in range(kk):
            a, b = i * k + j, i * k + (j + 1) % k
            c, d = (i + 1) * k + (j + 1) % k, (i + 1) * k + j
            faces += [(a, b, c), (a, c, d)]
    if closed_profile:
        for row in (0, p - 1):
            centre = len(verts)
            verts = np.vstack([verts, verts[row * k : (row + 1) * k].mean(axis=0)])
            for j in range(k):
                a, b = row * k + j, row * k + (j + 1) % k
                faces.append((centre, b, a) if row == 0 else (centre, a, b))
    return verts, np.array(faces, np.int64)


def _arch(half_width: float, front_z: float, depth: float, y: float, n: int) -> np.ndarray:
    t = np.linspace(-1.0, 1.0, n)
    x = half_width * np.sin(t * np.pi / 2)
    z = front_z - depth * (1 - np.cos(t * np.pi / 2))
    return np.column_stack([x, np.full(n, y), z])


def _teeth(upper: bool, inner_lip_z: float):
    # The upper incisors' edges 2 mm below the lip line, behind the closed lower lip (a relaxed
    # mouth's usual display; 1 mm above it they showed a third of the teeth that the demo's
    # open visemes show), the lower ones 2 mm behind them; the arch runs back to the molars.
    # The upper crowns' front lies INCISORS_BEHIND_LIP_MM behind the upper inner lip's midpoint.
    y = MOUTH_Y_MM + (-2.0 if upper else -1.5)
    h = 9.0 if upper else 8.0
    # Profile: (offset into the arch, height); the crown rises from the biting edge to the gum.
    s = 1.0 if upper else -1.0
    profile = np.array(
        [[0.0, 0.0], [0.8, s * 3.0], [1.2, s * h], [-4.5, s * h], [-5.5, s * 3.0], [-4.0, 0.0]]
    )
    crown_front = inner_lip_z - INCISORS_BEHIND_LIP_MM - (0.0 if upper else 2.0)
    path = _arch(21.0 if upper else 19.0, crown_front + profile[:, 0].min(), 26.0, y, 15)
    return _sweep(path, profile)


def _tongue(inner_lip_z: float):
    n_u, n_v = 12, 9
    u = np.linspace(-1, 1, n_u)
    v = np.linspace(0, 1, n_v)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    x = 17.0 * uu * (1 - 0.35 * vv)
    z = inner_lip_z - INCISORS_BEHIND_LIP_MM - 10.5 - 34.0 * vv  # tip behind the lower row
    y = (
        MOUTH_Y_MM
        - 7.0
        + 5.0 * np.sqrt(np.clip(1 - uu**2, 0, 1)) * (0.6 + 0.4 * np.sin(np.pi * vv))
    )
    top = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    bottom = top.copy()
    bottom[:, 1] = MOUTH_Y_MM - 7.5
    verts = np.vstack([top, bottom])
    faces = []
    off = n_u * n_v
    for i in range(n_u - 1):
        for j in range(n_v - 1):
            a, b, c, d = i * n_v + j, (i + 1) * n_v + j, (i + 1) * n_v + j + 1, i * n_v + j + 1
            faces += [
                (a, d, c),
                (a, c, b),
                (off + a, off + b, off + c),
                (off + a, off + c, off + d),
            ]
    return verts, np.array(faces, np.int64)


def _cavity(skin: np.ndarray, rim: np.ndarray, rings: int = 5):
    """A pouch behind the mouth whose first ring is the inner-lip loop `rim` (vertex ids)."""
    loop = skin[rim]
    centre = loop.mean(axis=0)
    verts, faces = [], []
    k = len(rim)
    n0 = len(skin)
    ring_ids = [np.asarray(rim)]
    for r in range(1, rings + 1):
        s = r / rings
        scale = np.array([1.0 - 0.25 * s, 1.0, 1.0])
        ring = centre + (loop - centre) * scale
        # widen vertically as it goes back (the oral cavity is taller than the lip opening)
        ring[:, 1] = (
            centre[1]
            + (loop[:, 1] - centre[1]) * (1 - s)
            + np.sign(loop[:, 1] - centre[1] + 1e-9) * 14.0 * np.sin(np.pi * s / 2)
            - 4.0 * s
        )
        ring[:, 2] = centre[2] - 45.0 * s
        ids = n0 + sum(len(v) for v in verts) + np.arange(k)
        verts.append(ring)
        ring_ids.append(ids)
    back = n0 + sum(len(v) for v in verts)
    verts.append(verts[-1].mean(axis=0, keepdims=True) + np.array([[0.0, 0.0, -3.0]]))
    for r in range(rings):
        a_ids, b_ids = ring_ids[r], ring_ids[r + 1]
        for j in range(k):
            a, b = a_ids[j], a_ids[(j + 1) % k]
            c, d = b_ids[(j + 1) % k], b_ids[j]
            faces += [(a, d, c), (a, c, b)]
    last = ring_ids[-1]
    for j in range(k):
        faces.append((last[j], back, last[(j + 1) % k]))
    return np.vstack(verts), np.array(faces, np.int64)


def generic_face(h_fine_mm: float = 1.25, h_coarse_mm: float = 4.0) -> dict[str, np.ndarray]:
    """Build the generic face.

    h_fine_mm   : grid step around the mouth (and in the strips through it).
    h_coarse_mm : grid step far from the mouth.

    Returns a dict in the template.npz layout: vertices (n, 3) float64 metres, faces (m, 3) int32
    (counter-clockwise seen from outside), part (n,) uint8 (`PART_NAMES`), landmarks (68,) int32
    (vertex of each iBUG-68 point), plus ``mouth_loop`` (k,) int32: the inner-lip loop (upper lip
    edge from the right inner corner to the left, then the lower edge back), the cavity's rim.
    """
    skin, tri, upper_ids, lower_ids, xy = _skin(h_fine_mm, h_coarse_mm)
    # Inner-lip loop: corners are the slit's end vertices on the lip line (shared by both lips).
    n_skin = len(skin)
    line = np.where(
        np.isclose(xy[:, 1], MOUTH_Y_MM) & (np.abs(xy[:, 0]) >= MOUTH_INNER_X_MM - 1e-6)
    )[0]
    right_corner = line[np.argmax(np.where(xy[line, 0] < 0, xy[line, 0], -np.inf))]
    left_corner = line[np.argmin(np.where(xy[line, 0] > 0, xy[line, 0], np.inf))]
    order = np.argsort(skin[upper_ids, 0])
    loop = np.concatenate([[right_corner], upper_ids[order], [left_corner], lower_ids[order][::-1]])
    inner_lip_z = float(skin[upper_ids[np.argmin(np.abs(xy[upper_ids, 0]))], 2])  # iBUG 62
    parts = [(skin, tri, SKIN)]
    for part, (v, f) in (
        (UPPER_TEETH, _teeth(True, inner_lip_z)),
        (LOWER_TEETH, _teeth(False, inner_lip_z)),
        (TONGUE, _tongue(inner_lip_z)),
    ):
        parts.append((v, f, part))
    cav_v, cav_f = _cavity(skin, loop)
    verts = [skin]
    faces = [tri]
    part = [np.full(n_skin, SKIN, np.uint8)]
    offset = n_skin
    for v, f, code in parts[1:]:
        verts.append(v)
        faces.append(f + offset)
        part.append(np.full(len(v), code, np.uint8))
        offset += len(v)
    # cavity faces index skin rim vertices (< n_skin) directly and its own vertices from n_skin
    verts.append(cav_v)
    faces.append(np.where(cav_f >= n_skin, cav_f - n_skin + offset, cav_f))
    part.append(np.full(len(cav_v), CAVITY, np.uint8))
    vertices = np.vstack(verts) * MM
    landmarks = np.empty(68, np.int32)
    for i, (lx, ly) in LANDMARKS_XY_MM.items():
        if 60 <= i <= 67:
            cand = lower_ids if i in LOWER_INNER_LIP else upper_ids
            if i in (60, 64):
                landmarks[i] = right_corner if i == 60 else left_corner
                continue
            landmarks[i] = cand[np.argmin(np.abs(xy[cand, 0] - lx))]
            continue
        d = (xy[:n_skin, 0] - lx) ** 2 + (xy[:n_skin, 1] - ly) ** 2
        if 48 <= i <= 59:
            # outer-lip points below the line belong to the lower lip's vertices
            d = d + np.where((xy[:n_skin, 1] < MOUTH_Y_MM) != (ly < MOUTH_Y_MM), 1e6, 0.0)
        landmarks[i] = int(np.argmin(d))
    return {
        "vertices": vertices.astype(np.float64),
        "faces": np.vstack(faces).astype(np.int32),
        "part": np.concatenate(part),
        "landmarks": landmarks,
        "mouth_loop": loop.astype(np.int32),
    }
