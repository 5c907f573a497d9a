"""Bake: each viseme's corrected photo into the shared UV atlas (the normalised texture).

Inputs:  photo        colour[v] photo_linear.exr, lin_rec709_scene
         fitted       fit[v] fitted.npz: vertices (n, 3) metres, faces (m, 3)
         atlas        uv_atlas atlas.npz: uv (k, 2), faces_uv (m, 3), vertex_of_uv (k,)
         calibration  session [camera] calibration: camera.json (OpenCV model, scanner frame)
         neutral      bake[neutral] texture.exr; None for the neutral viseme itself
         neutral_coverage  bake[neutral] coverage.png (which neutral texels its photo saw)
Settings: render.texture_px   texture side in texels (512 default, up to 4096)
Outputs: texture      texture.exr, half RGB linear, texture_px square, row 0 = top = v = 1
         texture_png  texture.png, 8-bit sRGB preview
         coverage     coverage.png, 8-bit grey per texel: 255 seen in this viseme's photo,
                      128 filled from the neutral texture, 64 inside the atlas but seen in no
                      photo (inpainted), 0 outside every chart (seam padding)
         report       bake.json: texel counts and fractions per code, per part, timing-free

Method
------
The paper normalises each viseme's texture to the neutral layout triangle by triangle: a texel
is carried by the two edge ratios (s, t) of its triangle. With one atlas shared by all visemes,
that is exactly what baking does:
1. Rasterise the atlas triangles in UV space once (cached per atlas and size): for each texel
   centre its triangle and barycentric coordinates (1 - s - t, s, t).
2. The texel's 3D point is the same (s, t) on the same triangle of this viseme's fitted mesh.
3. Project it through camera.json: x_cam = R X + t, pinhole, radial k1 k2 k3 and tangential
   p1 p2 distortion (OpenCV / Brown-Conrady), pixel (0, 0) the centre of the top-left pixel.
4. Visible if it lies in the photo, in front of the camera, within tolerance of the camera's
   depth buffer (every triangle of the fitted mesh, interior included, rasterised in distorted
   pixel space with depth interpolated as 1/z), not seen too obliquely, and not within
   outline_margin_m of the mesh's outline in the photo (a fit reaching a millimetre past the
   person's own outline there bakes the backdrop: the demo's chin). Where the photo's backdrop
   can be found (`backdrop_pixels`: the border's plain colour, reached from the border), the
   texels it shows are unseen instead, and the outline keeps no blind margin.
5. Bilinear sample of the photo. Skin texels not seen, or seen only within edge_margin_m of
   an occlusion edge of the photo or of a boundary between parts in it (`edge_pixels`: where
   fitting error gives them the other side's colour, the lips' rim against the cavity
   included), are taken from bake[neutral] where the neutral photo saw them, shifted by a
   smooth offset to this photo's light around them (at most NEUTRAL_OFFSET_MAX); the mouth's
   parts never are (the neutral's mouth is closed), and theirs is the wider
   mouth_edge_margin_m (the teeth's colour bleeds into the cavity's texels beside them).
   What is left is filled from known texels of the same part: skin by pull-push
   interpolation (Gortler et al. 1996), teeth, tongue and cavity by their median colour (a
   part seen clear of edges on fewer than MIN_PART_SEEN of its texels, as the upper teeth in
   a band between lip and cavity are, by the median of its samples near edges too; the
   cavity, the mouth's unlit back, by the median of the darker half: `part_fill`); then the
   empty atlas space around the charts (so that mipmaps and bilinear lookups across seams do
   not bleed black) from everything.

Gortler, S. J., Grzeszczuk, R., Szeliski, R., Cohen, M. F. (1996). The Lumigraph. SIGGRAPH.
"""
from __future__ import annotations

import hashlib
import json
import os
import threading
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import InputError, Stage, StageContext
from visemesh.texture.images import read_exr, read_png, srgb_encode, write_exr, write_png
from visemesh.formats import Faces, Image, Points, write_json
from visemesh.registration.generic_face import CAVITY, PART_NAMES, SKIN
from stages.params_check import check_params

VERSION = 36  # 2: texture.png encoded in float64 (visemesh.texture.images); 3: coverage.png written as
#              (h, w, 1): OpenImageIO 3.2 mis-reads a 2-D array (scrambled rows, heap damage);
#              unseen texels: neutral only where its photo saw them, inpainting per part;
#              4: a face's part is its highest corner code (the cavity's rim ring is cavity);
#              5: unseen teeth, tongue and cavity texels take their part's median colour;
#              6, 7: skin texels near the photo's occlusion edges come from the neutral
#              (edge_pixels); the mouth's parts never do; 8-11: part boundaries are edges,
#              a part seen only near edges takes the median of those samples; 12, 14: a
#              texel is seen only where its own part is nearest in its pixel; 13: an
#              experiment (mouth colours pooled over the visemes; dropped), 15-20 others
#              (mouth parts' colours by edge clearance, kept near edges, by mode: dropped);
#              21: skin's edge margin 2 -> 0.5 mm (the lips' rim is now fitted to the lips'
#              edges; fidelity mean +0.1 dB, SSIM +0.0025), the mouth parts' kept at 2 mm;
#              22 an experiment: a mouth part's fill from its colour pooled over all visemes'
#              clean pixels (right to 0.004 on the demo, but mean -0.75 dB: where the fit's
#              interior shows through a closed or tucked mouth, the photo's colour hides it);
#              24: texels within 1 mm of the mesh's outline in the photo are unseen (the
#              backdrop baked at the chin; 23, the same with the eyes' holes as outline);
#              25, 26 experiments: skin texels whose colour is 1.6x, 2x the neutral's in a
#              channel taken from the neutral (meant for FF's teeth on its chin; -1.1, -0.9 dB);
#              27 (luma at most the median's; SS +0.9, nn +1.8, ou -0.7), 28: the cavity's
#              fill from the darker half of its samples; 29 an experiment: the teeth's from
#              the brighter half (RR +0.4, oh -0.7, ou -0.6 dB); 30: texels where the photo
#              shows the backdrop are unseen (the chin tip's grey); 31: ... and then the
#              outline keeps no margin (mean +0.45 dB); 32, 33: skin from the neutral shifted
#              to this photo's light (32 unbounded: white patches on blended lips; 33 within
#              0.03); 34, 35 experiments: 25/26 again after 33, either way, at 1.5x and 2.5x
#              (-1.35, -0.55 dB; blends -0.55, -0.19): the photo is right there more often;
#              36: the cavity's first ring (from the inner lips in) baked as skin, the lips'
#              inner side (4 had made it cavity): mean +0.47 dB, E +2.5, blends +0.26

CALIBRATION_FIELDS = ("width", "height", "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3",
                      "rotation", "translation")
SEEN, FROM_NEUTRAL, INPAINTED, OUTSIDE = 255, 128, 64, 0
MIN_PART_SEEN = 0.01    # a mouth part seen clear of edges on fewer than this share of its
                        # texels takes its colour from its samples near edges too
MAX_TEXTURE_PX = 4096
BACKDROP_BORDER_PX = 8      # the photo's border this wide is the backdrop's sample
BACKDROP_MAX_SPREAD = 0.25  # a border whose colours spread more than this share of its level
                            # is no plain backdrop (a room, a crop through the subject): off
BACKDROP_TOLERANCE = 0.1    # a pixel within this share of the level (+ twice the spread) of
                            # the border's colour, in every channel, is backdrop
BACKDROP_MAX_COVER = 0.25   # backdrop over more of the mesh's pixels than this: not used
NEUTRAL_OFFSET_MAX = 0.03   # the most (linear, per channel) a neutral texel is shifted to
                            # meet this photo's light
TEXEL_CHUNK = 1 << 17   # texels per bake work item: fits in cache with its temporaries
CHUNK = 1 << 20          # candidate pixels per rasterisation chunk: bounds memory


@dataclass(frozen=True)
class Params:
    depth_tolerance_m: float = 0.002     # a texel within this of the depth buffer is visible
    depth_buffer_px: int = 1024          # longest side of the depth buffer (coarser = faster)
    min_cos: float = 0.15                # texels seen more obliquely than ~81 deg are not used
    edge_margin_m: float = 0.0005        # skin texels this near (on the surface) to where the
    edge_jump_m: float = 0.004           # photo's depth jumps by this much come from the neutral
    mouth_edge_margin_m: float = 0.002   # teeth, tongue, cavity texels this near: their part's fill
    outline_margin_m: float = 0.001      # texels this near the mesh's outline in view: unseen,
                                         # where the photo's backdrop is not found
    backdrop_from_border: bool = True    # texels on the photo's backdrop (the border's plain
                                         # colour, reached from the border): unseen

    def __post_init__(self) -> None:
        check_params(self, counts=("depth_buffer_px",),
                     non_negative=("depth_tolerance_m", "edge_margin_m", "edge_jump_m",
                                   "mouth_edge_margin_m", "outline_margin_m"),
                     ranges={"min_cos": (-1, 1)})


@dataclass(frozen=True)
class Camera:
    """camera.json, OpenCV convention: x_cam = R @ X + t; x right, y down, z forward."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float
    k2: float
    p1: float
    p2: float
    k3: float
    rotation: tuple
    translation: tuple

    @property
    def R(self) -> np.ndarray:
        return np.asarray(self.rotation, np.float64)

    @property
    def t(self) -> np.ndarray:
        return np.asarray(self.translation, np.float64)

    @property
    def centre(self) -> np.ndarray:
        """Where the camera is, scanner frame, metres."""
        return -self.R.T @ self.t


def parse_camera(data: dict, name: str = "camera.json") -> Camera:
    """Validate camera.json data; InputError names the missing or bad field."""
    if not isinstance(data, dict):
        raise InputError(f"{name}: a JSON object expected, got {type(data).__name__}")
    missing = [f for f in CALIBRATION_FIELDS if f not in data]
    if missing:
        raise InputError(f"{name}: missing calibration fields {missing}; the file needs "
                         f"{list(CALIBRATION_FIELDS)} (OpenCV intrinsics, distortion and pose)")
    try:
        values = {f: float(data[f]) for f in CALIBRATION_FIELDS[2:11]}
        width, height = int(data["width"]), int(data["height"])
        rot = np.asarray(data["rotation"], np.float64)
        trans = np.asarray(data["translation"], np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name}: calibration fields must be numbers (rotation 3x3, "
                         f"translation 3)") from None
    if rot.shape != (3, 3) or trans.shape != (3,):
        raise InputError(f"{name}: rotation must be 3x3 and translation 3 numbers, got "
                         f"{list(rot.shape)} and {list(trans.shape)}")
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-4) or np.linalg.det(rot) < 0:
        raise InputError(f"{name}: rotation is not a rotation matrix (R R^T != I or det < 0); "
                         f"re-export the calibration")
    if width <= 0 or height <= 0 or values["fx"] <= 0 or values["fy"] <= 0:
        raise InputError(f"{name}: width, height, fx and fy must be positive")
    return Camera(width=width, height=height, rotation=tuple(map(tuple, rot.tolist())),
                  translation=tuple(trans.tolist()), **values)


# --- Geometry -----------------------------------------------------------------------------------

def project(points: Points, cam: Camera, dtype: type = np.float64
            ) -> tuple[np.ndarray, np.ndarray]:
    """Project scanner-frame points into the photo.

    points : (n, 3) float, metres.  dtype : working precision (float32 is enough for texels:
    2e-4 px at 4096 px, and twice as fast).
    Returns pixels (n, 2) (x = column, y = row, (0, 0) the centre of the top-left pixel) and
    depth (n,), metres along the optical axis (<= 0: behind the camera), both ``dtype``.
    """
    p = np.asarray(points, dtype)
    u, v, z = project_xyz(p[:, 0], p[:, 1], p[:, 2], cam)
    return np.stack([u, v], axis=1), z


def project_xyz(x: np.ndarray, y: np.ndarray, z: np.ndarray, cam: Camera
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`project` on coordinate columns (n,) each, in their dtype: returns columns u, v, depth.

    Columns rather than (n, 3) rows because every step is then a contiguous 1-D operation.
    """
    dt = x.dtype.type
    r, t = cam.R, cam.t
    xc = x * dt(r[0, 0]) + y * dt(r[0, 1]) + z * dt(r[0, 2]) + dt(t[0])
    yc = x * dt(r[1, 0]) + y * dt(r[1, 1]) + z * dt(r[1, 2]) + dt(t[1])
    zc = x * dt(r[2, 0]) + y * dt(r[2, 1]) + z * dt(r[2, 2]) + dt(t[2])
    inv = 1 / np.maximum(zc, dt(1e-9))
    xc *= inv
    yc *= inv
    xx, yy, xy = xc * xc, yc * yc, xc * yc
    r2 = xx + yy
    radial = 1 + r2 * (dt(cam.k1) + r2 * (dt(cam.k2) + r2 * dt(cam.k3)))
    u = (xc * radial + dt(2 * cam.p1) * xy + dt(cam.p2) * (r2 + 2 * xx)) * dt(cam.fx) + dt(cam.cx)
    v = (yc * radial + dt(cam.p1) * (r2 + 2 * yy) + dt(2 * cam.p2) * xy) * dt(cam.fy) + dt(cam.cy)
    return u, v, zc


def rasterise(xy: np.ndarray, width: int, height: int, depth: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Every pixel centre inside every triangle, vectorised.

    xy    : (m, 3, 2) float triangle corners in pixels, pixel centres at integers.
    depth : optional (m, 3) positive depths; returned per pixel, interpolated as 1/z.
    Returns (pix, tri, bary, z): pix (p,) int64 flat index y * width + x, tri (p,) int32,
    bary (p, 3) float32 (weights of corners 0, 1, 2), z (p,) float32 or None. A pixel on an
    edge shared by two triangles appears once for each; degenerate triangles are skipped.
    """
    xy = np.asarray(xy, np.float64)
    lo = np.ceil(xy.min(axis=1) - 1e-9)
    hi = np.floor(xy.max(axis=1) + 1e-9)
    x0 = np.clip(lo[:, 0], 0, width - 1).astype(np.int64)
    y0 = np.clip(lo[:, 1], 0, height - 1).astype(np.int64)
    nx = np.where(hi[:, 0] < 0, 0, np.maximum(np.minimum(hi[:, 0], width - 1) - x0 + 1, 0))
    ny = np.where(hi[:, 1] < 0, 0, np.maximum(np.minimum(hi[:, 1], height - 1) - y0 + 1, 0))
    nx, ny = nx.astype(np.int64), ny.astype(np.int64)
    # Barycentrics as affine functions of the offset (dx, dy) from the box's first pixel:
    # bary_i = a_i dx + b_i dy + c_i. Offsets are small integers, so float32 is exact enough.
    (ax, ay), (bx, by), (cx, cy) = xy[:, 0].T, xy[:, 1].T, xy[:, 2].T
    area = (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)
    ok = (np.abs(area) > 1e-12) & (nx > 0) & (ny > 0)
    inv = np.where(ok, 1.0 / np.where(ok, area, 1.0), 0.0)
    ox, oy = x0 - ax, y0 - ay
    a1, b1 = (cy - ay) * inv, -(cx - ax) * inv
    a2, b2 = -(by - ay) * inv, (bx - ax) * inv
    coef = np.c_[a1, b1, a1 * ox + b1 * oy, a2, b2, a2 * ox + b2 * oy].astype(np.float32)
    counts = np.where(ok, nx * ny, 0)
    tris = np.flatnonzero(counts)
    # Chunks of whole triangles so that no chunk holds much more than CHUNK candidates;
    # independent, so they run on the cores side by side.
    ends = np.cumsum(counts[tris])
    cuts = np.unique(np.r_[np.searchsorted(ends, np.arange(CHUNK, ends[-1], CHUNK)) + 1,
                           len(tris)]) if len(tris) else np.zeros(0, np.int64)
    spans = list(zip(np.r_[0, cuts[:-1]].tolist(), cuts.tolist()))
    dep = None if depth is None else np.asarray(depth, np.float32)

    def one(span: tuple[int, int]) -> tuple:
        sel = tris[span[0]:span[1]]
        c = counts[sel]
        tri = np.repeat(sel, c)
        k = np.arange(len(tri), dtype=np.int64) - np.repeat(np.cumsum(c) - c, c)
        dy, dx = np.divmod(k, nx[tri])
        fx, fy = dx.astype(np.float32), dy.astype(np.float32)
        cf = coef[tri]
        w1 = cf[:, 0] * fx + cf[:, 1] * fy + cf[:, 2]
        w2 = cf[:, 3] * fx + cf[:, 4] * fy + cf[:, 5]
        w0 = 1 - w1 - w2
        inside = np.flatnonzero((w0 >= -1e-6) & (w1 >= -1e-6) & (w2 >= -1e-6))
        tri = tri[inside]
        bary = np.empty((len(inside), 3), np.float32)
        bary[:, 0], bary[:, 1], bary[:, 2] = w0[inside], w1[inside], w2[inside]
        np.clip(bary, 0, 1, out=bary)
        pix = (y0[tri] + dy[inside]) * width + x0[tri] + dx[inside]
        z = None if dep is None else 1 / (bary / dep[tri]).sum(axis=1)
        return pix, tri.astype(np.int32), bary, z

    parts = _thread_map(one, spans)
    if not parts:
        empty = np.zeros(0, np.int64)
        return (empty, empty.astype(np.int32), np.zeros((0, 3), np.float32),
                None if depth is None else np.zeros(0, np.float32))
    return (np.concatenate([q[0] for q in parts]), np.concatenate([q[1] for q in parts]),
            np.concatenate([q[2] for q in parts]),
            None if depth is None else np.concatenate([q[3] for q in parts]))


@dataclass(frozen=True)
class AtlasRaster:
    """Which texels of a size x size texture lie in which atlas triangle, and where in it."""

    size: int
    texel: np.ndarray      # (p,) int64 flat index row * size + col, unique, sorted
    tri: np.ndarray        # (p,) int32 triangle (face) index
    bary: np.ndarray       # (p, 3) float32 barycentric weights of the triangle's corners


_RASTER_CACHE: OrderedDict = OrderedDict()
_RASTER_LOCK = threading.Lock()


def rasterise_atlas(uv: np.ndarray, faces_uv: Faces, size: int) -> AtlasRaster:
    """Rasterise the atlas in texture space; cached in memory per (atlas bytes, size), so the
    visemes of one run share it.

    uv : (k, 2) float32 in [0, 1], v up.  faces_uv : (m, 3) int32.  size : texels per side.
    Texel (row r, col c) has its centre at u = (c + 0.5) / size, v = 1 - (r + 0.5) / size.
    """
    key = (hashlib.sha256(np.ascontiguousarray(uv, np.float32).tobytes()
                          + np.ascontiguousarray(faces_uv, np.int32).tobytes()).hexdigest(), size)
    with _RASTER_LOCK:
        if key in _RASTER_CACHE:
            _RASTER_CACHE.move_to_end(key)
            return _RASTER_CACHE[key]
    uv = np.asarray(uv, np.float64)
    pix = np.c_[uv[:, 0] * size - 0.5, (1.0 - uv[:, 1]) * size - 0.5]
    texel, tri, bary, _ = rasterise(pix[np.asarray(faces_uv)], size, size)
    # A texel on an edge shared by two triangles comes from both; keep one (the same point).
    # A scatter keeps the last writer per texel, which is all we need, without sorting.
    owner = np.full(size * size, -1, np.int64)
    owner[texel] = np.arange(len(texel))
    keep = owner[owner >= 0]
    raster = AtlasRaster(size, texel[keep], tri[keep], bary[keep])
    with _RASTER_LOCK:
        _RASTER_CACHE[key] = raster
        while len(_RASTER_CACHE) > 4:
            _RASTER_CACHE.popitem(last=False)
    return raster


def depth_buffer(vertices: Points, faces: Faces, cam: Camera, max_px: int,
                 face_part: np.ndarray | None = None
                 ) -> tuple[np.ndarray, float, np.ndarray | None]:
    """The camera's nearest depth per pixel of a (possibly coarser) depth image.

    face_part : (m,) uint8 part code per face, or None.
    Returns (zbuf (hd, wd) float32 metres, inf where empty; scale = depth px per photo px;
    the part code of the nearest face per pixel (hd, wd) int16, -1 where empty, or None).
    """
    scale = min(1.0, max_px / max(cam.width, cam.height))
    wd, hd = max(1, int(round(cam.width * scale))), max(1, int(round(cam.height * scale)))
    px, z = project(np.asarray(vertices, np.float64), cam)
    tri_z = z[faces]
    front = (tri_z > 1e-6).all(axis=1)
    # Depth pixel centres sit at photo coordinates (i + 0.5) / scale - 0.5.
    dpx = (px + 0.5) * scale - 0.5
    pix, tri, _, zz = rasterise(dpx[faces[front]], wd, hd, tri_z[front])
    zbuf = np.full(wd * hd, np.inf, np.float32)
    np.minimum.at(zbuf, pix, zz)
    labels = None
    if face_part is not None:
        labels = np.full(wd * hd, -1, np.int16)
        nearest = zz <= zbuf[pix]
        labels[pix[nearest]] = np.asarray(face_part)[np.flatnonzero(front)[tri[nearest]]]
        labels = labels.reshape(hd, wd)
    return zbuf.reshape(hd, wd), scale, labels


def widen(mask: np.ndarray, margin_px: float) -> np.ndarray:
    """(h, w) bool: the pixels within `margin_px` (a square's half side) of one of mask's."""
    from scipy import ndimage
    size = 2 * int(np.ceil(margin_px)) + 1
    return ndimage.maximum_filter(mask, size=size) if size > 1 else mask


def from_border(mask: np.ndarray) -> np.ndarray:
    """(h, w) bool: the pixels of mask's 4-connected regions that touch the image's border."""
    from scipy import ndimage
    labels, count = ndimage.label(mask)
    touching = np.zeros(count + 1, bool)
    touching[np.r_[labels[0], labels[-1], labels[:, 0], labels[:, -1]]] = True
    touching[0] = False
    return touching[labels]


def outline_pixels(zbuf: np.ndarray, margin_px: float) -> np.ndarray:
    """Pixels of a depth buffer (h, w) that the mesh covers within `margin_px` of where it
    ends against the nothing around it (its outline in this view), (h, w) bool."""
    from scipy import ndimage
    covered = np.isfinite(zbuf)
    # only the nothing around the mesh: holes in it (the eyes) are not its outline
    around = from_border(~covered)
    rim = covered & ndimage.binary_dilation(around, border_value=1)
    return widen(rim, margin_px) & covered


def backdrop_pixels(photo: Image, shape: tuple[int, int], scale: float) -> np.ndarray:
    """Pixels of a depth image (shape (hd, wd), `scale` depth px per photo px) whose photo
    pixel shows the backdrop, (hd, wd) bool.

    A studio portrait has the subject in front of a plain backdrop that fills the photo's
    border: the backdrop is the border's median colour, and the backdrop pixels are those
    within tolerance of it that the border reaches through such pixels (a grey patch of the
    colour chart, ringed by its dark frame, is not reached). A fitted mesh reaching past the
    person's outline in the photo (the demo's chin tip, where the photo looks down past the
    chin) otherwise bakes the backdrop's grey onto the skin. A border that is not one plain
    colour (a room, a photo cropped through the subject) marks nothing.
    """
    h, w = photo.shape[:2]
    b = BACKDROP_BORDER_PX
    ring = np.concatenate([photo[:b].reshape(-1, 3), photo[-b:].reshape(-1, 3),
                           photo[:, :b].reshape(-1, 3), photo[:, -b:].reshape(-1, 3)])
    level = np.median(ring, axis=0)
    spread = float((np.percentile(ring, 90, axis=0) - np.percentile(ring, 10, axis=0)).max())
    top = float(max(level.max(), 1e-3))
    hd, wd = shape
    if spread > BACKDROP_MAX_SPREAD * top:
        return np.zeros(shape, bool)
    tolerance = BACKDROP_TOLERANCE * top + 2.0 * spread
    near = np.abs(photo[..., 0] - level[0]) <= tolerance      # channel by channel: 6x faster
    for c in (1, 2):
        near &= np.abs(photo[..., c] - level[c]) <= tolerance
    backdrop = from_border(near)
    rows = np.clip(np.rint((np.arange(hd) + 0.5) / scale - 0.5), 0, h - 1).astype(np.int64)
    cols = np.clip(np.rint((np.arange(wd) + 0.5) / scale - 0.5), 0, w - 1).astype(np.int64)
    return backdrop[np.ix_(rows, cols)]


def edge_pixels(zbuf: np.ndarray, jump_m: float, labels: np.ndarray | None = None
                ) -> np.ndarray:
    """The pixels on either side of an occlusion edge of a depth buffer (h, w), (h, w) bool;
    `widen` gives them their margin.

    An edge is where the depth of 4-neighbouring pixels differs by more than `jump_m` (both
    finite: the lips over the mouth, the nose over the cheek). A fitted mesh is off by a
    millimetre or two at such edges, so texels close to them take the colour of the other side
    (the teeth on the lip's rim, the lip on the cavity); they are taken from the neutral's
    texture where its photo saw them, and from this photo only where it did not. The outline
    against the background is not an edge here (`outline_pixels` is: texels there are not seen
    at all, since the neutral's photo shows the same backdrop past them).

    labels (h, w) int, given: where neighbouring pixels show different parts (the lips' rim
    against the cavity, which the fit joins to the lips without a jump in depth) is an edge too,
    for the same reason: a millimetre off, the lip takes the cavity's colour.
    """
    edge = np.zeros(zbuf.shape, bool)
    for axis in (0, 1):
        a = np.moveaxis(zbuf, axis, 0)
        with np.errstate(invalid="ignore"):            # inf - inf where both are empty
            jump = np.isfinite(a[1:]) & np.isfinite(a[:-1]) & (np.abs(a[1:] - a[:-1]) > jump_m)
        if labels is not None:
            lab = np.moveaxis(labels, axis, 0)
            jump |= (lab[1:] >= 0) & (lab[:-1] >= 0) & (lab[1:] != lab[:-1])
        e = np.moveaxis(edge, axis, 0)
        e[1:] |= jump
        e[:-1] |= jump
    return edge


def bilinear(image: Image, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample (h, w, c) at pixel positions x (n,) = column, y (n,) = row, edges clamped.

    Returns (n, c) float32.
    """
    h, w, c = image.shape
    flat = np.ascontiguousarray(image, np.float32).reshape(-1, c)
    x = np.clip(x, 0, w - 1).astype(np.float32)
    y = np.clip(y, 0, h - 1).astype(np.float32)
    x0 = np.minimum(x.astype(np.int64), max(w - 2, 0))
    y0 = np.minimum(y.astype(np.int64), max(h - 2, 0))
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    i = y0 * w + x0
    dx, dy = (1 if w > 1 else 0), (w if h > 1 else 0)
    # np.take on rows is several times faster than fancy indexing here.
    top = np.take(flat, i, axis=0)
    top += (np.take(flat, i + dx, axis=0) - top) * fx
    i += dy
    bottom = np.take(flat, i, axis=0)
    bottom += (np.take(flat, i + dx, axis=0) - bottom) * fx
    top += (bottom - top) * fy
    return top


def pull_push(image: Image, known: np.ndarray) -> Image:
    """Fill unknown pixels from known ones by pull-push (Gortler et al. 1996).

    image : (h, w, c) float32; known : (h, w) bool. Known pixels are returned unchanged.
    """
    h, w, c = image.shape
    if known.all() or not known.any():
        return image.copy()
    side = 1 << int(np.ceil(np.log2(max(h, w, 2))))
    # Premultiplied colour (zero where unknown) and weight, capped at 1 per cell.
    colour = np.zeros((side, side, c), np.float32)
    weight = np.zeros((side, side), np.float32)
    colour[:h, :w] = image
    colour[:h, :w][~known] = 0
    weight[:h, :w] = known
    levels = [(colour, weight)]
    while levels[-1][1].shape[0] > 1:        # pull: 2x2 sums, as four strided adds
        col, wt = levels[-1]
        csum = col[0::2, 0::2] + col[1::2, 0::2] + col[0::2, 1::2] + col[1::2, 1::2]
        wsum = wt[0::2, 0::2] + wt[1::2, 0::2] + wt[0::2, 1::2] + wt[1::2, 1::2]
        # Normalise to weight min(wsum, 1): a cell with any data counts as fully known.
        csum *= (np.minimum(wsum, 1) / np.maximum(wsum, 1e-12))[..., None]
        levels.append((csum, np.minimum(wsum, 1)))
    filled = levels[-1][0] / np.maximum(levels[-1][1], 1e-12)[..., None]
    for col, wt in reversed(levels[1:-1]):   # push: fill the holes from the coarser level
        up = np.repeat(np.repeat(filled, 2, axis=0), 2, axis=1)
        filled = col + up * (1 - wt[..., None])
    # Finest level: only the unknown pixels take a value, straight from the parent cell.
    out = np.array(image, np.float32)
    ry, rx = np.nonzero(~known)
    out[ry, rx] = filled[ry // 2, rx // 2]
    return out


# --- The bake -----------------------------------------------------------------------------

def bake_texture(photo: Image, vertices: Points, faces: Faces, uv: np.ndarray, faces_uv: Faces,
                 cam: Camera, size: int, neutral: Image | None = None,
                 params: Params = Params(), neutral_seen: np.ndarray | None = None,
                 part: np.ndarray | None = None, texel_codes: np.ndarray | None = None
                 ) -> tuple[Image, np.ndarray]:
    """Bake a photo into the atlas.

    photo    : (h, w, 3) float32 linear, h, w == cam.height, cam.width.
    vertices : (n, 3) float metres, this viseme's fitted mesh; faces (m, 3) int32.
    uv       : (k, 2) float32 atlas in [0, 1]; faces_uv (m, 3) int32, same triangle order.
    neutral  : (size, size, 3) float32 texture to take unseen texels from, or None.
    neutral_seen : (size, size) bool, which neutral texels its own photo saw (coverage SEEN);
               None: every neutral texel is taken. Texels that neither photo saw are inpainted.
    part     : (n,) uint8 part codes of the mesh vertices, or None. Given, texels inpainted are
               filled from known texels of the same part only (teeth from teeth, not from the
               skin chart packed next to them in the atlas).
    texel_codes : `texel_parts` of this atlas and `part`, when the caller has them already.
    Returns texture (size, size, 3) float32 (row 0 = top = v = 1) and coverage (size, size)
    uint8 with codes SEEN, FROM_NEUTRAL, INPAINTED, OUTSIDE.
    """
    faces = np.asarray(faces, np.int64)
    faces_uv = np.asarray(faces_uv, np.int64)
    if len(faces) != len(faces_uv):
        raise InputError(f"atlas has {len(faces_uv)} triangles, the fitted mesh {len(faces)}; "
                         f"the atlas must be made from the same template (re-run uv_atlas)")
    raster = rasterise_atlas(uv, faces_uv, size)
    v = np.asarray(vertices, np.float64)
    face_part = None if part is None else face_parts(faces, part)
    zbuf, scale, labels = depth_buffer(v, faces, cam, params.depth_buffer_px, face_part)
    # The margin in depth-buffer pixels at the mesh's median depth (faces vary little in depth).
    depth = float(np.median(zbuf[np.isfinite(zbuf)])) if np.isfinite(zbuf).any() else 1.0
    px_per_m = cam.fx * scale / max(depth, 1e-6)
    # One map, two margins: bit 1 near an edge for skin texels, bit 2 for the mouth's parts;
    # bit 4 where the photo shows the backdrop, or failing that near the mesh's outline in
    # this view, where a millimetre's reach past the person's own outline bakes the backdrop
    # (the demo's chin): not seen at all.
    jumps = edge_pixels(zbuf, params.edge_jump_m, labels)
    unseen = None
    if params.backdrop_from_border:
        # Where the photo shows the backdrop (a pixel more: texels sample bilinearly), unless
        # that is much of the mesh (then the subject wears the backdrop's colour). Found, it
        # replaces the outline's blind margin, which also hid good skin along the outline
        # (the demo: 1 mm of margin on top of it cost the mean 0.45 dB, each viseme 0.1-2.1).
        covered = np.isfinite(zbuf)
        backdrop = widen(backdrop_pixels(photo, zbuf.shape, scale), 1) & covered
        if backdrop.any() and backdrop.sum() <= BACKDROP_MAX_COVER * covered.sum():
            unseen = backdrop
    if unseen is None:
        unseen = outline_pixels(zbuf, params.outline_margin_m * px_per_m)
    edges = (widen(jumps, params.edge_margin_m * px_per_m)
             | 2 * widen(jumps, params.mouth_edge_margin_m * px_per_m)
             | 4 * unseen).astype(np.uint8)
    # Obliquity per triangle (they are small): its normal against the direction to the camera,
    # either side, since the depth test already rejects the far side of the head.
    tri_v = v[faces]
    normal = np.cross(tri_v[:, 1] - tri_v[:, 0], tri_v[:, 2] - tri_v[:, 0])
    view = cam.centre - tri_v.mean(axis=1)
    cos = np.abs((normal * view).sum(axis=1)) / np.maximum(
        np.linalg.norm(normal, axis=1) * np.linalg.norm(view, axis=1), 1e-20)
    facing = cos >= params.min_cos
    columns = [np.ascontiguousarray(v[:, d], np.float32) for d in range(3)]
    photo = np.ascontiguousarray(photo, np.float32)
    # Texels in independent chunks: small enough to stay in cache, spread over the cores
    # (numpy releases the GIL); each chunk's result is the same whatever the thread count.
    n = len(raster.texel)
    spans = [(i, min(i + TEXEL_CHUNK, n)) for i in range(0, n, TEXEL_CHUNK)]

    def one(span: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        return _bake_span(raster, span, faces, columns, facing, cam, zbuf, edges, scale, photo,
                          params.depth_tolerance_m, labels, face_part)

    results = _thread_map(one, spans)
    visible = np.concatenate([r[0] for r in results]) if results else np.zeros(0, bool)
    near_edge = np.concatenate([r[1] for r in results]) if results else np.zeros(0, bool)
    texture = np.zeros((size * size, 3), np.float32)
    coverage = np.full(size * size, OUTSIDE, np.uint8)
    seen = raster.texel[visible]
    if results:
        texture[seen] = np.concatenate([r[2] for r in results])
    coverage[raster.texel] = INPAINTED
    coverage[seen] = SEEN
    codes = texel_codes
    if codes is None and face_part is not None:
        codes = face_part[raster.tri]          # texel_parts, from the faces' parts above
    skin = np.ones(n, bool) if codes is None else codes == SKIN
    # The mouth's parts seen near an edge are left to their part's fill: the neutral's mouth is
    # closed, so what its photo showed over them is lip.
    drop = raster.texel[near_edge & ~skin]
    coverage[drop] = INPAINTED
    if neutral is not None:
        # Unseen skin texels, and skin seen only near an occlusion edge of this photo, come from
        # the neutral where its photo saw them: its own inpainted texels are guesses from
        # neighbouring charts, worse than this viseme's.
        take = raster.texel[(~visible | near_edge) & skin]
        flat_neutral = np.asarray(neutral, np.float32).reshape(-1, 3)
        both = raster.texel[visible & ~near_edge & skin]
        if neutral_seen is not None:
            ns = np.asarray(neutral_seen, bool).reshape(-1)
            take = take[ns[take]]
            both = both[ns[both]]
        # ... corrected by a smooth offset (pull-push of this photo minus the neutral over the
        # skin both saw clear of edges), so that they meet this photo's light and exposure
        # around them; held within NEUTRAL_OFFSET_MAX, as larger differences are the two fits
        # disagreeing on which point is which (FF's teeth on its lip texels), not light.
        diff = np.zeros((size * size, 3), np.float32)
        diff[both] = texture[both] - flat_neutral[both]
        have = np.zeros(size * size, bool)
        have[both] = True
        offset = pull_push(diff.reshape(size, size, 3), have.reshape(size, size)).reshape(-1, 3)
        texture[take] = flat_neutral[take] + np.clip(offset[take], -NEUTRAL_OFFSET_MAX,
                                                      NEUTRAL_OFFSET_MAX)
        coverage[take] = FROM_NEUTRAL
    texture = texture.reshape(size, size, 3)
    coverage = coverage.reshape(size, size)
    known = (coverage == SEEN) | (coverage == FROM_NEUTRAL)
    if codes is not None:
        weak = np.zeros(size * size, bool)
        weak[drop] = True
        texture, known = _inpaint_by_part(texture, known, raster, codes, weak.reshape(size, size))
    return pull_push(texture, known), coverage


def part_fill(samples: np.ndarray, code: int) -> np.ndarray:
    """The colour (3,) that a mouth part's unseen texels take from its samples (k, 3), linear.

    Their median; for the cavity, the median of the darker half (by luma). The cavity is the
    mouth's unlit back, and a cavity seen only beside the teeth, tongue and lips takes their
    colours in most of its samples: the median of all of them made the demo's SS cavity the
    teeth's white and nn's the lips' red.
    """
    if code == CAVITY and len(samples) >= 2:
        luma = samples @ np.array([0.2126, 0.7152, 0.0722])
        samples = samples[np.argsort(luma, kind="stable")[:len(samples) // 2]]
    return np.median(samples, axis=0)


def _inpaint_by_part(texture: Image, known: np.ndarray, raster: AtlasRaster,
                     codes: np.ndarray, weak: np.ndarray | None = None
                     ) -> tuple[Image, np.ndarray]:
    """Fill each part's unknown texels from that part's known texels alone.

    The atlas packs charts of different parts side by side, so one pull-push over the whole
    texture paints unseen teeth with skin or eye colours. Skin is filled by pull-push (it
    continues smoothly); the mouth's parts take the median colour of their known texels: their
    known texels border the lips, and pull-push spread the lips' colour over the unseen back of
    the cavity, which is dark. Parts with no known texel are left to the final, global pass.
    codes (p,) is each rasterised texel's part (`texel_parts`). weak (size, size) bool, or None:
    texels seen only near an edge, whose samples are still in `texture`; they count for a mouth
    part's median when fewer than MIN_PART_SEEN of its texels are known. Returns the texture
    and the updated known mask (size, size).
    """
    size = texture.shape[0]
    out = texture.copy()
    flat_known = known.reshape(-1)
    done = flat_known.copy()
    flat_weak = np.zeros_like(flat_known) if weak is None else weak.reshape(-1)
    for code in np.unique(codes):
        texels = raster.texel[codes == code]
        have = flat_known[texels]
        todo = texels[~have]
        if code != SKIN and have.sum() < MIN_PART_SEEN * len(texels):
            # Seen (almost) only near edges (the upper teeth between lip and cavity): the
            # median of those samples, which bears a share of the neighbours' colours.
            have = have | flat_weak[texels]
        if len(todo) == 0 or not have.any():
            continue
        if code == SKIN:
            mine = np.zeros(size * size, bool)
            mine[texels[have]] = True
            filled = pull_push(texture, mine.reshape(size, size)).reshape(-1, 3)
            out.reshape(-1, 3)[todo] = filled[todo]
        else:
            out.reshape(-1, 3)[todo] = part_fill(texture.reshape(-1, 3)[texels[have]], code)
        done[todo] = True
    return out, done.reshape(size, size)


def _bake_span(raster: AtlasRaster, span: tuple[int, int], faces: np.ndarray,
               columns: list[np.ndarray], facing: np.ndarray, cam: Camera, zbuf: np.ndarray,
               edges: np.ndarray, scale: float, photo: Image, tolerance_m: float,
               labels: np.ndarray | None = None, face_part: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Texels raster[span]: whether each is seen (n,) bool, whether it is seen near an
    occlusion edge (n,) bool, and the colours of the seen ones (seen, 3). Given the depth
    buffer's part `labels` (made from `face_part`), a texel is seen only where the nearest
    surface in its pixel is of its own part: the depth tolerance alone let the teeth a few
    millimetres behind closed lips take the lips' colour as their own."""
    lo, hi = span
    tri = raster.tri[lo:hi]
    b = raster.bary[lo:hi]
    corner = np.take(faces, tri, axis=0)                             # (n, 3) vertex indices
    # The texel's 3D point: the same barycentric (s, t) on this viseme's triangle.
    xyz = [np.take(c, corner[:, 0]) * b[:, 0] + np.take(c, corner[:, 1]) * b[:, 1]
           + np.take(c, corner[:, 2]) * b[:, 2] for c in columns]
    pu, pv, z = project_xyz(*xyz, cam)
    visible = ((z > 1e-6) & (pu >= -0.5) & (pu <= cam.width - 0.5)
               & (pv >= -0.5) & (pv <= cam.height - 0.5) & np.take(facing, tri))
    hd, wd = zbuf.shape
    dx = np.clip(np.rint((pu + 0.5) * scale - 0.5), 0, wd - 1).astype(np.int64)
    dy = np.clip(np.rint((pv + 0.5) * scale - 0.5), 0, hd - 1).astype(np.int64)
    at = dy * wd + dx
    visible &= z <= np.take(zbuf.reshape(-1), at) + tolerance_m
    if labels is not None:
        visible &= np.take(labels.reshape(-1), at) == np.take(face_part, tri)
    flags = np.take(edges.reshape(-1), at)
    visible &= (flags & 4) == 0
    bit = 1 if face_part is None else np.where(np.take(face_part, tri) == SKIN, 1, 2)
    near_edge = ((flags & bit) > 0) & visible
    return visible, near_edge, bilinear(photo, pu[visible], pv[visible])


def _thread_map(func, work: list) -> list:
    """[func(w) for w in work] on up to 2 threads (the cores this is sized for), in order."""
    workers = min(2, os.cpu_count() or 1, len(work))
    if workers <= 1:
        return [func(w) for w in work]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(func, work))


def face_parts(faces: Faces, part: np.ndarray) -> np.ndarray:
    """The part code (skin, teeth, ...) of each face, (m,): the highest code of its corners,
    except the cavity's first ring of faces, which shares its rim vertices with the inner
    lips: the lips' inner side, skin (lip-red, from the photo or the lips beside it). Baked
    as cavity, that ring showed as a dark band under the upper lip and dark wedges at the
    mouth's corners from a camera lower than the scanner that fitted the rim (the demo's E
    +2.5 dB, ih +1.2, mean +0.47 as skin)."""
    codes = np.asarray(part)[np.asarray(faces)]
    out = codes.max(axis=1)
    rim = (codes.min(axis=1) == SKIN) & (out == CAVITY)
    out[rim] = SKIN
    return out


def texel_parts(raster: AtlasRaster, faces: Faces, part: np.ndarray) -> np.ndarray:
    """The part code of each rasterised texel, (p,): its face's (`face_parts`)."""
    return face_parts(faces, part)[raster.tri]


def render_view(vertices: Points, faces: Faces, uv: np.ndarray, faces_uv: Faces,
                texture: Image, cam: Camera, background: float = 0.0) -> Image:
    """The forward model of `bake_texture`: what the camera sees of a textured mesh.

    Rasterises the mesh in distorted pixel space with a z-buffer, interpolates UV
    perspective-correctly and samples ``texture`` (size, size, 3) bilinearly. Used by tests and
    bench/texture.py to make photos with a known ground-truth texture.
    Returns (cam.height, cam.width, 3) float32, linear.
    """
    faces = np.asarray(faces, np.int64)
    px, z = project(np.asarray(vertices, np.float64), cam)
    front = (z[faces] > 1e-6).all(axis=1)
    sel = np.flatnonzero(front)
    pix, tri, bary, zz = rasterise(px[faces[sel]], cam.width, cam.height, z[faces[sel]])
    order = np.lexsort((zz, pix))
    pix, first = np.unique(pix[order], return_index=True)
    tri, bary = sel[tri[order][first]], bary[order][first].astype(np.float64)
    # Perspective-correct weights: screen-space barycentrics divided by depth, renormalised.
    w = bary / z[faces[tri]]
    w /= w.sum(axis=1, keepdims=True)
    tuv = np.einsum("pk,pkd->pd", w, np.asarray(uv, np.float64)[np.asarray(faces_uv)[tri]])
    size = texture.shape[0]
    txy = np.c_[tuv[:, 0] * size - 0.5, (1 - tuv[:, 1]) * size - 0.5]
    out = np.full((cam.height * cam.width, 3), background, np.float32)
    out[pix] = bilinear(texture, txy[:, 0], txy[:, 1])
    return out.reshape(cam.height, cam.width, 3)


# --- Files ----------------------------------------------------------------------------------

def load_npz(path: Path, keys: tuple[str, ...], what: str) -> dict[str, np.ndarray]:
    """Read named arrays from an .npz; InputError names the file and the missing key."""
    try:
        with np.load(path) as data:
            missing = [k for k in keys if k not in data]
            if missing:
                raise InputError(f"{Path(path).name}: {what} lacks arrays {missing}; "
                                 f"re-run the stage that makes it")
            return {k: data[k] for k in keys}
    except (OSError, ValueError) as exc:
        raise InputError(f"{Path(path).name}: cannot read {what} ({exc})") from None


def read_camera(path: Path | None) -> Camera:
    if path is None:
        raise InputError("session [camera] calibration is not set; name camera.json, the "
                         "studio's calibration (intrinsics, distortion, pose in the scanner frame)")
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(f"{Path(path).name}: cannot read ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{Path(path).name}: not valid JSON (line {exc.lineno}: {exc.msg})"
                         ) from None
    return parse_camera(data, Path(path).name)


def read_texture(path: Path, size: int, fix: str = "re-run bake") -> Image:
    """A texture.exr in the shared atlas as (size, size, 3) float32 linear; InputError names
    the file, its size and `fix` where it is not size px."""
    texture = read_exr(Path(path), fix=fix)
    if texture.shape[:2] != (size, size):
        raise InputError(f"{Path(path).name}: {texture.shape[1]} px, expected {size}; {fix}")
    return texture


def read_coverage(path: Path | None, size: int) -> np.ndarray:
    """coverage.png as (size, size) uint8 codes; InputError names the file."""
    if path is None:
        raise InputError("bake[neutral] coverage.png is missing; re-run bake for the neutral")
    codes = read_png(path, fix="re-run bake")
    if codes.shape[:2] != (size, size):
        raise InputError(f"{Path(path).name}: coverage is not {size} px; re-run bake")
    return codes[..., 0]


def check(inputs, setting, params: Params) -> None:
    """Before anything runs: camera.json parses and holds a whole camera."""
    read_camera(inputs.get("calibration"))


def run(ctx: StageContext, params: Params) -> None:
    size = int(ctx.setting("render.texture_px"))
    if not 16 <= size <= MAX_TEXTURE_PX:
        raise InputError(f"session [render] texture_px = {size}: must be 16..{MAX_TEXTURE_PX}")
    cam = read_camera(ctx.input("calibration"))
    photo = read_exr(ctx.input("photo"))
    if photo.shape[:2] != (cam.height, cam.width):
        raise InputError(f"photo for {ctx.item}: {photo.shape[1]}x{photo.shape[0]} px, but "
                         f"camera.json says {cam.width}x{cam.height}; use the calibration of "
                         f"the camera and resolution that took the photos")
    fitted = load_npz(ctx.input("fitted"), ("vertices", "faces", "part"), "fitted mesh")
    atlas = load_npz(ctx.input("atlas"), ("uv", "faces_uv"), "atlas")
    neutral_path = ctx.input("neutral")
    neutral = neutral_seen = None
    if neutral_path is not None:
        neutral = read_texture(neutral_path, size, "re-run bake for the neutral")
        neutral_seen = read_coverage(ctx.input("neutral_coverage"), size) == SEEN
    raster = rasterise_atlas(atlas["uv"], atlas["faces_uv"], size)
    parts = texel_parts(raster, fitted["faces"], fitted["part"])
    texture, coverage = bake_texture(photo, fitted["vertices"], fitted["faces"], atlas["uv"],
                                     atlas["faces_uv"], cam, size, neutral, params,
                                     neutral_seen, fitted["part"], parts)
    write_exr(ctx.output("texture"), texture, half=True)
    write_png(ctx.output("texture_png"), np.rint(srgb_encode(texture) * 255).astype(np.uint8))
    write_png(ctx.output("coverage"), coverage)
    codes = coverage.reshape(-1)[raster.texel]
    in_atlas = len(raster.texel)
    report = {
        "texture_px": size,
        "texels_in_atlas": int(in_atlas),
        "seen_fraction": round(float((codes == SEEN).mean()) if in_atlas else 0.0, 6),
        "from_neutral_fraction": round(float((codes == FROM_NEUTRAL).mean())
                                       if in_atlas else 0.0, 6),
        "inpainted_fraction": round(float((codes == INPAINTED).mean()) if in_atlas else 0.0, 6),
        "seen_fraction_by_part": {
            PART_NAMES.get(int(p), str(int(p))): round(float((codes[parts == p] == SEEN).mean()),
                                                       6)
            for p in np.unique(parts)},
        "coverage_codes": {"seen": SEEN, "from_neutral": FROM_NEUTRAL, "inpainted": INPAINTED,
                           "outside_atlas": OUTSIDE},
    }
    ctx.log.info("seen %.1f%% of %d texels", 100 * report["seen_fraction"], in_atlas)
    write_json(ctx.output("report"), report)


STAGE = Stage(name="bake", version=VERSION, params=Params, over="visemes",
              inputs={"photo": "colour.photo_linear", "fitted": "fit.fitted",
                      "atlas": "uv_atlas.atlas", "calibration": "session:camera.calibration",
                      "neutral": "bake[neutral].texture",
                      "neutral_coverage": "bake[neutral].coverage"},
              outputs={"texture": "texture.exr", "texture_png": "texture.png",
                       "coverage": "coverage.png", "report": "bake.json"},
              settings=("render.texture_px",),
              publish={"coverage": "textures/{viseme}.coverage.png"},
              tools=("OpenImageIO",),
              run=run, check=check)
