"""A 24-patch colour chart (ColorChecker) in a photo: its patch grid through the homography of
its four corner patches, the patches' median colours, automatic detection
(colour-checker-detection's segmentation), and the chart's reference colours.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pipeline import InputError
from visemesh.formats import Image

# Patch grid on the upright chart: 6 columns x 4 rows, patch k (1-based) at column (k-1) % 6,
# row (k-1) // 6. Corner patches in the order chart_corners_px gives them.
GRID_COLUMNS, GRID_ROWS = 6, 4
CORNER_PATCHES = (1, 6, 24, 19)
CORNER_GRID = np.array(
    [[(k - 1) % GRID_COLUMNS, (k - 1) // GRID_COLUMNS] for k in CORNER_PATCHES], np.float64
)
INNER_FRACTION = 0.4  # of the patch pitch: well inside a patch (patches are ~85 % of it)
SAMPLES_PER_SIDE = 9
# colour-science's 24-patch charts (a test keeps the list true): `check` knows these names
# without importing colour-science, which takes seconds; another name is looked up there.
CHARTS_24 = (
    "ColorChecker 1976",
    "ColorChecker 2005",
    "BabelColor Average",
    "ColorChecker24 - Before November 2014",
    "ColorChecker24 - After November 2014",
    "babel_average",
    "cc2005",
    "ccb2014",
    "cca2014",
)


def reference_rgb(chart: str) -> np.ndarray:
    """The chart's 24 reference colours, (24, 3) float64, linear Rec.709 (D65, Bradford)."""
    import colour

    if chart not in colour.CCS_COLOURCHECKERS:
        raise InputError(
            f"session [camera] chart {chart!r} is unknown; use a colour-science "
            f"chart name such as 'ColorChecker24 - After November 2014'"
        )
    cc = colour.CCS_COLOURCHECKERS[chart]
    xyY = np.array(list(cc.data.values()), np.float64)
    if len(xyY) != 24:
        raise InputError(
            f"session [camera] chart {chart!r} has {len(xyY)} patches; "
            f"only 24-patch charts are supported"
        )
    return np.asarray(
        colour.XYZ_to_RGB(
            colour.xyY_to_XYZ(xyY),
            "sRGB",
            illuminant=cc.illuminant,
            chromatic_adaptation_transform="Bradford",
            apply_cctf_encoding=False,
        ),
        np.float64,
    )


def homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The 3 x 3 projective map taking 4 points ``src`` (4, 2) onto ``dst`` (4, 2) (DLT)."""
    rows = []
    for (x, y), (u, v) in zip(np.asarray(src, np.float64), np.asarray(dst, np.float64)):
        rows.append([x, y, 1, 0, 0, 0, -u * x, -u * y, -u])
        rows.append([0, 0, 0, x, y, 1, -v * x, -v * y, -v])
    _, _, vt = np.linalg.svd(np.array(rows))
    h = vt[-1].reshape(3, 3)
    return h / h[2, 2]


def patch_centres(corners_px: np.ndarray) -> np.ndarray:
    """Pixel centres (24, 2) of patches 1..24 from the centres of patches 1, 6, 24, 19 (4, 2)."""
    h = homography(CORNER_GRID, corners_px)
    grid = np.array(
        [[k % GRID_COLUMNS, k // GRID_COLUMNS] for k in range(GRID_COLUMNS * GRID_ROWS)], np.float64
    )
    return _apply_h(h, grid)


def _apply_h(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.c_[pts, np.ones(len(pts))] @ h.T
    return p[:, :2] / p[:, 2:3]


def patch_pixels(corners_px: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """The pixels each patch is sampled at: columns and rows (24, 81) int, patch order 1..24.

    corners_px : (4, 2) float, x = column, y = row: centres of patches 1, 6, 24, 19.
    Raises InputError if a patch leaves a width x height photo.
    """
    h = homography(CORNER_GRID, corners_px)
    offsets = np.linspace(-0.5, 0.5, SAMPLES_PER_SIDE) * INNER_FRACTION
    ox, oy = np.meshgrid(offsets, offsets)
    lattice = np.c_[ox.ravel(), oy.ravel()]
    cols, rows = [], []
    for k in range(24):
        with np.errstate(all="ignore"):  # corners on one line: no homography, refused below
            pts = _apply_h(h, lattice + [k % GRID_COLUMNS, k // GRID_COLUMNS])
        inside = (
            np.isfinite(pts).all()
            and np.all(np.rint(pts) >= 0)
            and np.rint(pts[:, 0]).max() < width
            and np.rint(pts[:, 1]).max() < height
        )
        if not inside:
            raise InputError(
                f"chart patch {k + 1} lies outside the photo ({width}x{height}); "
                f"check session [camera] chart_corners_px"
            )
        cols.append(np.rint(pts[:, 0]).astype(int))
        rows.append(np.rint(pts[:, 1]).astype(int))
    return np.array(cols), np.array(rows)


def sample_patches(image: Image, corners_px: np.ndarray) -> np.ndarray:
    """Median colour of the inner part of each patch.

    image      : (h, w, 3) float32, linear.
    corners_px : (4, 2) float, x = column, y = row: centres of patches 1, 6, 24, 19.
    Returns (24, 3) float64 in patch order 1..24. Raises InputError if a patch leaves the image.
    """
    height, width = image.shape[:2]
    cols, rows = patch_pixels(corners_px, width, height)
    out = np.empty((24, 3))
    for k in range(24):
        out[k] = np.median(image[rows[k], cols[k]].astype(np.float64), axis=0)
    return out


def detect_chart(display_rgb: Image) -> list[np.ndarray]:
    """Candidate corner-patch centres (4, 2) for a chart found automatically.

    display_rgb : (h, w, 3) float32, display-encoded (sRGB-like) in [0, 1], as the detector
    (colour-checker-detection, segmentation) is tuned for. Returns one candidate per
    orientation of each detected chart; [] when none is found.
    """
    from colour_checker_detection import detect_colour_checkers_segmentation
    from colour_checker_detection.detection import SETTINGS_SEGMENTATION_COLORCHECKER_CLASSIC

    height, width = display_rgb.shape[:2]
    working_width = SETTINGS_SEGMENTATION_COLORCHECKER_CLASSIC["working_width"]
    found = detect_colour_checkers_segmentation(np.clip(display_rgb, 0, 1), additional_data=True)
    # The detector turns a portrait image 90 deg clockwise and scales it to working_width;
    # undo both to get corners in the photo's own pixels.
    portrait = width < height
    ratio = (height if portrait else width) / working_width
    candidates = []
    for data in found:
        quad = np.asarray(data.quadrilateral, np.float64) * ratio
        if portrait:
            quad = np.c_[quad[:, 1], (height - 1) - quad[:, 0]]
        # The quadrilateral bounds the patch grid; its long sides run along the 6 columns.
        # Order its corners cyclically, start on a long side, then move the corners half a
        # patch inwards (grid -0.5..5.5 x -0.5..3.5 -> centres 0..5 x 0..3).
        centre = quad.mean(axis=0)
        angle = np.arctan2(quad[:, 1] - centre[1], quad[:, 0] - centre[0])
        quad = quad[np.argsort(angle)]
        if np.linalg.norm(quad[1] - quad[0]) < np.linalg.norm(quad[2] - quad[1]):
            quad = np.roll(quad, -1, axis=0)
        outer = np.array([[-0.5, -0.5], [5.5, -0.5], [5.5, 3.5], [-0.5, 3.5]])
        h = homography(outer, quad)
        centres = _apply_h(h, CORNER_GRID)
        for turn in (0, 2):  # the chart and the same chart turned 180 deg
            order = np.roll(centres, -turn, axis=0)
            candidates.append(order)
            candidates.append(order[[1, 0, 3, 2]])  # mirrored reading, for a flipped image
    return candidates


class NoChartFound(InputError):
    """No chart in a photo (an InputError: a viseme's photo may then take the neutral's)."""


def patch_names(chart: str) -> list[str]:
    """The names of the chart's 24 patches, in patch order 1..24 (colour-science's)."""
    import colour

    return list(colour.CCS_COLOURCHECKERS[chart].data)


def chart_corners(value: Any) -> np.ndarray | None:
    """session [camera] chart_corners_px as (4, 2) float64 pixels, None when empty (find the
    chart); InputError for anything but 4 [x, y] pairs of finite numbers."""
    if isinstance(value, (list, tuple)) and len(value) == 0:
        return None

    def number(c) -> bool:
        return isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c)

    if not (
        isinstance(value, (list, tuple))
        and len(value) == 4
        and all(isinstance(p, (list, tuple)) and len(p) == 2 and all(map(number, p)) for p in value)
    ):
        raise InputError(
            f"session [camera] chart_corners_px: 4 [x, y] pairs expected (centres "
            f"of patches 1, 6, 24, 19 in the photo's pixels, finite numbers), got "
            f"{value!r}; fix them, or write [] to find the chart automatically"
        )
    return np.asarray(value, np.float64)


def check_chart(chart: str) -> None:
    """InputError unless ``chart`` names a 24-patch chart colour-science knows."""
    if not isinstance(chart, str):
        raise InputError(
            f"session [camera] chart {chart!r} is not a chart name; use e.g. "
            f"'ColorChecker24 - After November 2014'"
        )
    if chart not in CHARTS_24:
        reference_rgb(chart)
