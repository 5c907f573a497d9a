"""The lips as the viseme's photo shows them: landmarks 48-67 from colour, placed on the scan.

A range scan sees the lips' shape but not where the red of the lips (the vermilion) ends and
the skin begins, nor where a pressed or tucked lip meets its partner; the photo shows both
(the reason a fit from the geometry alone misses the outer contour of rolled and everted lips).
Starting from where a first fit put the 20 lip landmarks, projected into the photo through
camera.json:

1. Lip colour: the photo's red-green chromaticity ((R - G) / (R + G + B), which shading and
   exposure leave alone) on a patch about the mouth, smoothed by `SMOOTH_MM`. Its level on the
   lips (between the first fit's outer and inner contours) and on the skin (a ring outside)
   set the threshold halfway between; where the two differ by less than `MIN_CONTRAST` times
   the skin's own spread, the photo says nothing about the lips and nothing is taken from it.
2. The mouth: the pixels of lip colour, or dark enough to be the mouth's cavity, and what they
   enclose (teeth), connected to the mouth's middle. Its ends along the line between the first
   fit's corners are the mouth corners (48, 54).
3. The outer contour (49-53, 55-59): from each point's place along the corner-to-corner line
   (the first fit's fraction of the way, put on the found corners), out across the line to
   where the lip colour ends (the threshold's crossing, below a pixel).
4. The inner contour (60-67): down from the upper border and up from the lower one, along the
   same cross lines, to the first pixel that is not lip (teeth: no lip colour; cavity: dark).
   Where the two walks meet without leaving the lip, the mouth is shut there and both points
   lie on the darkest line between the lips (where they meet). The inner corners (60, 64) are
   the opening's ends, or the meeting line's places at their fractions where it is shut.
5. Onto the scan: each pixel's ray meets the scan where the points seen within
   `BACKPROJECT_MM` of it lie foremost (nearest the camera: what the photo sees there).

Each landmark comes with its edge's contrast (the colour's change across the edge over the
skin's spread): how sure the photo is of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from visemesh.formats import Image, Points
from visemesh.texture.camera import Camera, project

SMOOTH_MM = 0.25  # the chromaticity's smoothing: the photo's noise, not the lip's edge
MIN_CONTRAST = 4.0  # lips vs skin, in the skin's own standard deviations
DARK_SHARE = 0.35  # a pixel darker than this share of the lips' luminance is the cavity
SKIN_RING_MM = (3.0, 6.0)  # the skin's colour is taken this far outside the first contour
PATCH_MARGIN_MM = 12.0  # the photo's patch reaches this far beyond the first lip contour
BACKPROJECT_MM = 1.0  # scan points seen this near a landmark's pixel carry it
FRONT_DEPTH_MM = 3.0  # ... those within this of the foremost of them
STEP_PX = 0.25  # sampling step along the search lines
CORNER_BAND_MM = 4.0  # a mouth corner is the mouth's end within this of the corner line,
# refined on the line from this far inside it
LIP_REACH_MM = 25.0  # a lip's red border lies within this of the line between the corners
SEAL_MM = 0.8  # gaps in the lip colour this wide are closed before the mouth is filled

UPPER_OUTER = (49, 50, 51, 52, 53)
LOWER_OUTER = (59, 58, 57, 56, 55)  # left to right, as UPPER_OUTER
UPPER_INNER = (61, 62, 63)
LOWER_INNER = (67, 66, 65)
LIP_BODY_PAIRS = ((50, 61), (51, 62), (52, 63), (58, 67), (57, 66), (56, 65))


@dataclass(frozen=True)
class PhotoLips:
    """points {ibug: (3,) metres on the scan}; pixels {ibug: (2,)}; contrast {ibug: float}
    (the edge's colour change over the skin's spread; 0 where the mouth is shut); `shut`
    the inner points found on the line where the lips meet; `why` is set where the photo gave
    nothing (then all the dicts are empty)."""

    points: dict
    pixels: dict
    contrast: dict
    shut: tuple = ()
    why: str = ""


def _chromaticity(rgb: np.ndarray) -> np.ndarray:
    total = rgb.sum(axis=-1)
    return (rgb[..., 0] - rgb[..., 1]) / np.maximum(total, 1e-4)


def _luminance(rgb: np.ndarray) -> np.ndarray:
    return rgb @ np.array([0.2126, 0.7152, 0.0722], np.float32)


def _sample(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    from scipy.ndimage import map_coordinates

    return map_coordinates(
        img, [xy[..., 1].ravel(), xy[..., 0].ravel()], order=1, mode="nearest"
    ).reshape(xy.shape[:-1])


def _crossing(values: np.ndarray, level: float, k: int) -> float:
    """Where values[k] >= level > values[k + 1] (or the other way) crosses level, as a
    fractional index."""
    a, b = values[k], values[k + 1]
    return k + (a - level) / (a - b) if a != b else k + 0.5


def find_photo_lips(photo: Image, cam: Camera, estimate: np.ndarray, scan: Points) -> PhotoLips:
    """The lip landmarks as the photo shows them (module docstring).

    photo    : (h, w, 3) float32, linear RGB, the viseme's (colour-corrected) photo.
    cam      : its calibration, scanner frame.
    estimate : (20, 3) metres, a first fit's landmarks 48-67 (the search starts there).
    scan     : (n, 3) metres, the viseme's scan points.
    """
    from scipy.ndimage import binary_closing, binary_fill_holes, gaussian_filter, label

    e2, depth = project(np.asarray(estimate, np.float64), cam)
    if np.any(depth <= 0):
        return PhotoLips({}, {}, {}, why="the lips lie behind the camera")
    px_mm = cam.fx * 1e-3 / float(np.median(depth))
    lo = np.floor(e2.min(axis=0) - PATCH_MARGIN_MM * px_mm).astype(int)
    hi = np.ceil(e2.max(axis=0) + PATCH_MARGIN_MM * px_mm).astype(int)
    h, w = photo.shape[:2]
    if lo[0] < 0 or lo[1] < 0 or hi[0] >= w or hi[1] >= h:
        return PhotoLips({}, {}, {}, why="the mouth is not wholly inside the photo")
    patch = np.clip(photo[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1].astype(np.float32), 0, None)
    sigma = SMOOTH_MM * px_mm
    chroma = gaussian_filter(_chromaticity(patch), sigma)
    lum = gaussian_filter(_luminance(patch), sigma)
    p2 = {i: e2[i - 48] - lo for i in range(48, 68)}  # patch pixels

    # 1. the colour's levels on the lips and the skin
    centre = (p2[48] + p2[54]) / 2
    axis = (p2[54] - p2[48]) / np.linalg.norm(p2[54] - p2[48])
    up = np.array([axis[1], -axis[0]])
    if (p2[51] - centre) @ up < 0:
        up = -up
    body = np.array([(p2[a] + p2[b]) / 2 for a, b in LIP_BODY_PAIRS])
    lip_level = float(np.median(_sample(chroma, body)))
    lip_lum = float(np.median(_sample(lum, body)))
    outer = [48, *UPPER_OUTER, 54, *LOWER_OUTER[::-1]]
    ring = []
    for i in outer:
        out = p2[i] - centre
        out /= max(np.linalg.norm(out), 1e-9)
        for r in np.linspace(*SKIN_RING_MM, 4):
            ring.append(p2[i] + r * px_mm * out)
    skin = _sample(chroma, np.array(ring))
    skin_level = float(np.median(skin))
    spread = 1.4826 * float(np.median(np.abs(skin - np.median(skin)))) + 1e-4  # robust sd
    contrast = (lip_level - skin_level) / spread
    if contrast < MIN_CONTRAST:
        return PhotoLips(
            {}, {}, {}, why=f"the lips' colour stands {contrast:.1f} sd from the skin's"
        )
    level = (lip_level + skin_level) / 2

    # 2. the mouth's pixels
    lip = chroma > level
    # the lips enclose what the mouth shows (teeth, tongue, the dark cavity); closed over gaps
    # a little wider than the lip's thin ends at the corners
    seal = int(np.ceil(SEAL_MM * px_mm))
    disc = np.hypot(*np.mgrid[-seal : seal + 1, -seal : seal + 1]) <= seal
    mouth = binary_fill_holes(binary_closing(np.pad(lip, seal), disc))[seal:-seal, seal:-seal]
    parts, _ = label(mouth)
    c = np.round(centre).astype(int)
    near = parts[max(c[1] - 2, 0) : c[1] + 3, max(c[0] - 2, 0) : c[0] + 3]
    ids = near[near > 0]
    if not len(ids):
        return PhotoLips({}, {}, {}, why="no lip colour at the mouth's middle")
    mouth = parts == np.bincount(ids).argmax()
    rows, cols = np.nonzero(mouth)
    pix = np.stack([cols, rows], axis=1).astype(np.float64)
    across = (pix - centre) @ up
    along = (pix - centre) @ axis
    band = np.abs(across) <= CORNER_BAND_MM * px_mm

    def edge_along(start: np.ndarray, direction: np.ndarray, reach_px: float) -> tuple:
        """(pixel, contrast) where the mouth ends going from `start` (inside it) along
        `direction`: the lip colour's threshold crossing nearest the mask's edge."""
        t = np.arange(0.0, reach_px, STEP_PX)
        line = start + t[:, None] * direction
        inside = _sample(mouth.astype(np.float32), line) > 0.5
        if not inside[0] or inside.all():
            return None, 0.0
        k = int(np.argmin(inside)) - 1  # the last step inside
        values = _sample(chroma, line)
        near = np.arange(max(k - 8, 0), min(k + 8, len(values) - 1))
        cross = near[(values[near] >= level) & (values[near + 1] < level)]
        if len(cross):
            k = int(cross[np.argmin(np.abs(cross - k))])
            f = _crossing(values, level, k)
        else:
            f = k + 0.5
        slope = abs(values[max(k - 4, 0)] - values[min(k + 5, len(values) - 1)])
        return start + f * STEP_PX * direction, float(slope / spread)

    found_px: dict[int, np.ndarray] = {}
    sure: dict[int, float] = {}
    # corners: the mouth's ends along the corner line, refined on the row through them
    for i, sign in ((48, -1.0), (54, 1.0)):
        if not band.any():
            break
        j = np.argmax(sign * along[band])
        end = pix[band][j]
        start = end - sign * axis * CORNER_BAND_MM * px_mm
        p, s = edge_along(start, sign * axis, 2 * CORNER_BAND_MM * px_mm)
        found_px[i], sure[i] = (end if p is None else p), s
    if 48 not in found_px:
        return PhotoLips({}, {}, {}, why="no mouth corners in the photo")
    span = found_px[54] - found_px[48]

    def foot(i: int) -> np.ndarray:
        """Point i's place on the found corner line, at the first fit's fraction of the way."""
        f = (p2[i] - p2[48]) @ axis / max((p2[54] - p2[48]) @ axis, 1e-9)
        return found_px[48] + np.clip(f, 0.0, 1.0) * span

    # 3. the outer contour: across the corner line, out to where the colour ends
    reach = LIP_REACH_MM * px_mm
    for ids_, sign in ((UPPER_OUTER, 1.0), (LOWER_OUTER, -1.0)):
        for i in ids_:
            p, s = edge_along(foot(i), sign * up, reach)
            if p is not None:
                found_px[i], sure[i] = p, s

    # 4. the inner contour along the cross lines of the inner points (61 above 67, ...)
    opening = mouth & (~lip | (lum < DARK_SHARE * lip_lum))
    shut = []
    for top, bottom in zip(UPPER_INNER, LOWER_INNER):
        base = (foot(top) + foot(bottom)) / 2
        a, _ = edge_along(base, up, reach)
        b, _ = edge_along(base, -up, reach)
        if a is None or b is None:
            continue
        line = a + np.linspace(0, 1, max(int(np.linalg.norm(b - a) / STEP_PX), 2))[:, None] * (
            b - a
        )
        open_ = _sample(opening.astype(np.float32), line) > 0.5
        if open_.any():
            k0, k1 = np.flatnonzero(open_)[[0, -1]]
            found_px[top], found_px[bottom] = line[k0], line[k1]
            gap = lip_level - float(np.median(_sample(chroma, line[open_])))
            sure[top] = sure[bottom] = abs(gap) / spread
        else:
            found_px[top] = found_px[bottom] = line[int(np.argmin(_sample(lum, line)))]
            sure[top] = sure[bottom] = 0.0
            shut += [top, bottom]
    # inner corners: the opening's ends along the corner line, or the meeting line's place
    rows_o, cols_o = np.nonzero(opening)
    opix = np.stack([cols_o, rows_o], axis=1).astype(np.float64)
    oalong = (opix - centre) @ axis if len(opix) else np.zeros(0)
    for i, sign in ((60, -1.0), (64, 1.0)):
        if len(opix):
            j = np.argmax(sign * oalong)
            found_px[i], sure[i] = opix[j], 0.0
        else:
            found_px[i], sure[i] = foot(i), 0.0
            shut.append(i)

    # 5. onto the scan
    s2, sdepth = project(np.asarray(scan, np.float64), cam)
    s2 = s2 - lo
    keep = (sdepth > 0) & np.all(
        (s2 >= -px_mm) & (s2 <= np.array(mouth.shape[::-1]) + px_mm), axis=1
    )
    s2, sdepth, s3 = s2[keep], sdepth[keep], np.asarray(scan, np.float64)[keep]
    radius = BACKPROJECT_MM * px_mm
    points, pixels, contrast_out = {}, {}, {}
    for i, q in found_px.items():
        d = np.linalg.norm(s2 - q, axis=1)
        near_ = d <= radius
        if not near_.any():
            continue
        front = near_ & (sdepth <= sdepth[near_].min() + FRONT_DEPTH_MM * 1e-3)
        wgt = np.exp(-0.5 * (d[front] / (radius / 2)) ** 2)
        points[i] = (s3[front] * wgt[:, None]).sum(axis=0) / wgt.sum()
        pixels[i] = q + lo
        contrast_out[i] = round(float(sure[i]), 2)
    return PhotoLips(points, pixels, contrast_out, tuple(sorted(set(shut))))


def photo_landmarks(
    photo: Image | None,
    cam: Camera | None,
    first: np.ndarray,
    scan: Points,
    given: dict[int, np.ndarray],
    max_move_mm: float,
) -> tuple[dict[int, np.ndarray], PhotoLips | None]:
    """The lip landmarks to fit a viseme again with, from its photo, and what the photo gave.

    first (20, 3): a first fit's landmarks 48-67. Returns ({ibug: (3,)}, lips): the landmarks
    found that are not `given` and lie within `max_move_mm` of the first fit's, and the
    search's `PhotoLips` (None where there is no photo or every lip landmark is given).
    """
    if photo is None or cam is None or all(i in given for i in range(48, 68)):
        return {}, None
    if tuple(photo.shape[:2]) != (cam.height, cam.width):
        why = f"the photo is {photo.shape[1]}x{photo.shape[0]}, camera.json's {cam.width}x{cam.height}"
        return {}, PhotoLips({}, {}, {}, why=why)
    lips = find_photo_lips(photo, cam, first, scan)
    taken = {
        i: p
        for i, p in lips.points.items()
        if i not in given and np.linalg.norm(p - first[i - 48]) * 1e3 <= max_move_mm
    }
    return taken, lips
