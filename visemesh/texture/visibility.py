"""What a camera sees of a mesh, per pixel: its depth buffer (with the part nearest in each
pixel), the mesh's outline and occlusion edges in the view, and the photo's plain backdrop.
"""

from __future__ import annotations

import numpy as np

from visemesh.formats import Faces, Image, Points
from visemesh.geometry.raster import rasterise
from visemesh.texture.camera import Camera, project

BACKDROP_BORDER_PX = 8  # the photo's border this wide is the backdrop's sample
BACKDROP_MAX_SPREAD = 0.25  # a border whose colours spread more than this share of its level
# is no plain backdrop (a room, a crop through the subject): off
BACKDROP_TOLERANCE = 0.1  # a pixel within this share of the level (+ twice the spread) of
# the border's colour, in every channel, is backdrop
BACKDROP_MAX_COVER = 0.25  # backdrop over more of the mesh's pixels than this: not used


def depth_buffer(
    vertices: Points, faces: Faces, cam: Camera, max_px: int, face_part: np.ndarray | None = None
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
    ring = np.concatenate(
        [
            photo[:b].reshape(-1, 3),
            photo[-b:].reshape(-1, 3),
            photo[:, :b].reshape(-1, 3),
            photo[:, -b:].reshape(-1, 3),
        ]
    )
    level = np.median(ring, axis=0)
    spread = float((np.percentile(ring, 90, axis=0) - np.percentile(ring, 10, axis=0)).max())
    top = float(max(level.max(), 1e-3))
    hd, wd = shape
    if spread > BACKDROP_MAX_SPREAD * top:
        return np.zeros(shape, bool)
    tolerance = BACKDROP_TOLERANCE * top + 2.0 * spread
    near = np.abs(photo[..., 0] - level[0]) <= tolerance  # channel by channel: 6x faster
    for c in (1, 2):
        near &= np.abs(photo[..., c] - level[c]) <= tolerance
    backdrop = from_border(near)
    rows = np.clip(np.rint((np.arange(hd) + 0.5) / scale - 0.5), 0, h - 1).astype(np.int64)
    cols = np.clip(np.rint((np.arange(wd) + 0.5) / scale - 0.5), 0, w - 1).astype(np.int64)
    return backdrop[np.ix_(rows, cols)]


def edge_pixels(zbuf: np.ndarray, jump_m: float, labels: np.ndarray | None = None) -> np.ndarray:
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
        with np.errstate(invalid="ignore"):  # inf - inf where both are empty
            jump = np.isfinite(a[1:]) & np.isfinite(a[:-1]) & (np.abs(a[1:] - a[:-1]) > jump_m)
        if labels is not None:
            lab = np.moveaxis(labels, axis, 0)
            jump |= (lab[1:] >= 0) & (lab[:-1] >= 0) & (lab[1:] != lab[:-1])
        e = np.moveaxis(edge, axis, 0)
        e[1:] |= jump
        e[:-1] |= jump
    return edge
