"""Baking a photo into the shared UV atlas: each texel's point on the fitted mesh projected
into the photo, kept where the camera sees it clear of edges, outline and backdrop, the rest
taken from the neutral's texture or filled per part (the method: stages/bake.py, docs/method.md).
Also the forward model, `render_view`, that makes photos of a textured mesh.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline import InputError
from visemesh.formats import Faces, Image, Points
from visemesh.geometry.raster import rasterise
from visemesh.parallel import thread_map
from visemesh.params_check import check_params
from visemesh.registration.generic_face import SKIN
from visemesh.texture.atlas import AtlasRaster, face_parts, rasterise_atlas
from visemesh.texture.camera import Camera, project, project_xyz
from visemesh.texture.fill import inpaint_by_part, pull_push
from visemesh.texture.visibility import (
    BACKDROP_MAX_COVER,
    backdrop_pixels,
    depth_buffer,
    edge_pixels,
    outline_pixels,
    widen,
)

# Coverage codes, one per texel: seen in this viseme's photo, filled from the neutral's
# texture, inside the atlas but seen in no photo (inpainted), outside every chart.
SEEN, FROM_NEUTRAL, INPAINTED, OUTSIDE = 255, 128, 64, 0
NEUTRAL_OFFSET_MAX = 0.03  # the most (linear, per channel) a neutral texel is shifted to
# meet this photo's light
TEXEL_CHUNK = 1 << 17  # texels per bake work item: fits in cache with its temporaries


@dataclass(frozen=True)
class Params:
    """How `bake_texture` decides which texels a photo sees (the bake stage's parameters)."""

    depth_tolerance_m: float = 0.002  # a texel within this of the depth buffer is visible
    depth_buffer_px: int = 1024  # longest side of the depth buffer (coarser = faster)
    min_cos: float = 0.15  # texels seen more obliquely than ~81 deg are not used
    edge_margin_m: float = 0.0005  # skin texels this near (on the surface) to where the
    edge_jump_m: float = 0.004  # photo's depth jumps by this much come from the neutral
    mouth_edge_margin_m: float = 0.002  # teeth, tongue, cavity texels this near: their part's fill
    outline_margin_m: float = 0.001  # texels this near the mesh's outline in view: unseen,
    # where the photo's backdrop is not found
    backdrop_from_border: bool = True  # texels on the photo's backdrop (the border's plain
    # colour, reached from the border): unseen

    def __post_init__(self) -> None:
        check_params(
            self,
            counts=("depth_buffer_px",),
            non_negative=(
                "depth_tolerance_m",
                "edge_margin_m",
                "edge_jump_m",
                "mouth_edge_margin_m",
                "outline_margin_m",
            ),
            ranges={"min_cos": (-1, 1)},
        )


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


def bake_texture(
    photo: Image,
    vertices: Points,
    faces: Faces,
    uv: np.ndarray,
    faces_uv: Faces,
    cam: Camera,
    size: int,
    neutral: Image | None = None,
    params: Params = Params(),
    neutral_seen: np.ndarray | None = None,
    part: np.ndarray | None = None,
    texel_codes: np.ndarray | None = None,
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
        raise InputError(
            f"atlas has {len(faces_uv)} triangles, the fitted mesh {len(faces)}; "
            f"the atlas must be made from the same template (re-run uv_atlas)"
        )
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
        # replaces the outline's blind margin, which also hid good skin along the outline.
        covered = np.isfinite(zbuf)
        backdrop = widen(backdrop_pixels(photo, zbuf.shape, scale), 1) & covered
        if backdrop.any() and backdrop.sum() <= BACKDROP_MAX_COVER * covered.sum():
            unseen = backdrop
    if unseen is None:
        unseen = outline_pixels(zbuf, params.outline_margin_m * px_per_m)
    edges = (
        widen(jumps, params.edge_margin_m * px_per_m)
        | 2 * widen(jumps, params.mouth_edge_margin_m * px_per_m)
        | 4 * unseen
    ).astype(np.uint8)
    # Obliquity per triangle (they are small): its normal against the direction to the camera,
    # either side, since the depth test already rejects the far side of the head.
    tri_v = v[faces]
    normal = np.cross(tri_v[:, 1] - tri_v[:, 0], tri_v[:, 2] - tri_v[:, 0])
    view = cam.centre - tri_v.mean(axis=1)
    cos = np.abs((normal * view).sum(axis=1)) / np.maximum(
        np.linalg.norm(normal, axis=1) * np.linalg.norm(view, axis=1), 1e-20
    )
    facing = cos >= params.min_cos
    columns = [np.ascontiguousarray(v[:, d], np.float32) for d in range(3)]
    photo = np.ascontiguousarray(photo, np.float32)
    # Texels in independent chunks: small enough to stay in cache, spread over the cores
    # (numpy releases the GIL); each chunk's result is the same whatever the thread count.
    n = len(raster.texel)
    spans = [(i, min(i + TEXEL_CHUNK, n)) for i in range(0, n, TEXEL_CHUNK)]

    def one(span: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        return _bake_span(
            raster,
            span,
            faces,
            columns,
            facing,
            cam,
            zbuf,
            edges,
            scale,
            photo,
            params.depth_tolerance_m,
            labels,
            face_part,
        )

    results = thread_map(one, spans)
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
        codes = face_part[raster.tri]  # texel_parts, from the faces' parts above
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
        texture[take] = flat_neutral[take] + np.clip(
            offset[take], -NEUTRAL_OFFSET_MAX, NEUTRAL_OFFSET_MAX
        )
        coverage[take] = FROM_NEUTRAL
    texture = texture.reshape(size, size, 3)
    coverage = coverage.reshape(size, size)
    known = (coverage == SEEN) | (coverage == FROM_NEUTRAL)
    if codes is not None:
        weak = np.zeros(size * size, bool)
        weak[drop] = True
        texture, known = inpaint_by_part(texture, known, raster, codes, weak.reshape(size, size))
    return pull_push(texture, known), coverage


def _bake_span(
    raster: AtlasRaster,
    span: tuple[int, int],
    faces: np.ndarray,
    columns: list[np.ndarray],
    facing: np.ndarray,
    cam: Camera,
    zbuf: np.ndarray,
    edges: np.ndarray,
    scale: float,
    photo: Image,
    tolerance_m: float,
    labels: np.ndarray | None = None,
    face_part: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Texels raster[span]: whether each is seen (n,) bool, whether it is seen near an
    occlusion edge (n,) bool, and the colours of the seen ones (seen, 3). Given the depth
    buffer's part `labels` (made from `face_part`), a texel is seen only where the nearest
    surface in its pixel is of its own part: the depth tolerance alone let the teeth a few
    millimetres behind closed lips take the lips' colour as their own."""
    lo, hi = span
    tri = raster.tri[lo:hi]
    b = raster.bary[lo:hi]
    corner = np.take(faces, tri, axis=0)  # (n, 3) vertex indices
    # The texel's 3D point: the same barycentric (s, t) on this viseme's triangle.
    xyz = [
        np.take(c, corner[:, 0]) * b[:, 0]
        + np.take(c, corner[:, 1]) * b[:, 1]
        + np.take(c, corner[:, 2]) * b[:, 2]
        for c in columns
    ]
    pu, pv, z = project_xyz(*xyz, cam)
    visible = (
        (z > 1e-6)
        & (pu >= -0.5)
        & (pu <= cam.width - 0.5)
        & (pv >= -0.5)
        & (pv <= cam.height - 0.5)
        & np.take(facing, tri)
    )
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


def render_view(
    vertices: Points,
    faces: Faces,
    uv: np.ndarray,
    faces_uv: Faces,
    texture: Image,
    cam: Camera,
    background: float = 0.0,
) -> Image:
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
