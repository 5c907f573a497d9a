"""Colour: decode each viseme's photo to linear light and correct it against its ColorChecker.

Inputs:  photo         the viseme's photo (session [camera] photos): anything OpenImageIO reads,
                       8/16-bit integer or float, RGB or RGBA, encoded as [camera] encoding says
         neutral       colour[neutral] colour.json; None for the neutral itself
Settings: camera.encoding       OCIO colour space of the files (OpenImageIO's built-in config)
          camera.chart          colour-science chart name (reference values of the 24 patches)
          camera.chart_corners_px  optional [[x, y] x 4]: centres of patches 1 (dark skin),
                                6 (bluish green), 24 (black), 19 (white) in the photo's pixels;
                                empty: the chart is found automatically
Outputs: photo_linear  photo_linear.exr, float RGB, lin_rec709_scene, corrected
         report        colour.json: method, matrix, chart corners, per-patch dE2000 before and
                       after, their mean and max

Method
------
1. OpenImageIO reads the file as float and converts it with its OCIO config from the declared
   encoding to ``lin_rec709_scene`` (ImageBufAlgo.colorconvert).
2. The chart: given corners, or colour-checker-detection's segmentation detector (run on the
   display-encoded image, the way it is tuned). The 6 x 4 patch grid is mapped through the
   homography of the four corner patches, so a chart seen in perspective is sampled right.
   Each patch value is the per-channel median of a 9 x 9 sample lattice over its inner 40 %,
   which ignores the gaps, glare specks and a slightly misplaced corner.
3. An automatically found chart has two possible orientations (it is symmetric under a 180 deg
   turn, and may be portrait or landscape); the one whose 3 x 3 fit leaves the smaller error wins.
4. Grey-ramp linearisation (on by default): the six neutral patches give each channel's tone
   curve (piecewise power law), undone before the colour fit, since a matrix cannot undo a
   camera response that is not the declared encoding.
   A patch channel the camera clipped (its median at the photo's ceiling in that channel: half
   its samples are the image's maximum) says only that the colour is at least that bright; it
   takes no part in the ramp or the fit. Kept in, the demo's white patch, clipped in red under
   the warm light, made the ramp's top segment map red 0.96-1.0 onto 0.59-0.88, and the teeth
   (albedo 0.62, 0.58, 0.48) came out (0.80, 0.53, 0.48), dE2000 15; 0.04 without it.
5. The reference colours (the chart's xyY under its illuminant, D50) are adapted to D65
   (Bradford) and expressed in linear Rec.709; a correction is fitted from measured to reference
   with colour-science (Cheung et al. 2004 least squares 3 x 3; Finlayson, Mackiewicz and Hurlbert
   2015 root-polynomial; Vandermonde polynomial) and applied to the whole image.
6. dE2000 (CIE 2000) per patch between measurement and reference, both as CIE Lab under D65;
   the report's mean and max after correction are over the patches not clipped (`de2000_after`;
   over all 24 in `de2000_after_all`), as a clipped patch's colour is not in the photo.
7. A viseme's photo in which no chart is found takes the neutral's correction (one session, one
   studio light; the chart need be in the neutral's photo only): its report says so
   (`correction_from`, the figures those of the neutral's chart). The neutral's photo must
   show the chart.

Before anything runs, `check` refuses a photo that does not open, is not RGB(A), is of an
implausible size or is cut short, an encoding or chart that is not known, and chart corners that
are not 4 finite [x, y] pairs with every patch inside the photo (whether a chart is found is
only known when the stage runs: detection takes seconds).

Cheung, V., Westland, S., Connah, D., Ripamonti, C. (2004). A comparative study of the
characterisation of colour cameras by means of neural networks and polynomial transforms.
Coloration Technology 120, 19-25.
Finlayson, G. D., Mackiewicz, M., Hurlbert, A. (2015). Color Correction Using Root-Polynomial
Regression. IEEE Transactions on Image Processing 24(5), 1460-1470.
"""
from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import InputError, Stage, StageContext
from visemesh.formats import Image, write_json
from visemesh.texture.images import LINEAR_SPACE, srgb_encode, write_exr
from stages.params_check import check_params

VERSION = 4  # 2: previews through visemesh.texture.images (float64 sRGB encoding); 3, 4: clipped patches out

WORKING_SPACE = LINEAR_SPACE
# Patch grid on the upright chart: 6 columns x 4 rows, patch k (1-based) at column (k-1) % 6,
# row (k-1) // 6. Corner patches in the order chart_corners_px gives them.
GRID_COLUMNS, GRID_ROWS = 6, 4
CORNER_PATCHES = (1, 6, 24, 19)
CORNER_GRID = np.array([[(k - 1) % GRID_COLUMNS, (k - 1) // GRID_COLUMNS]
                        for k in CORNER_PATCHES], np.float64)
INNER_FRACTION = 0.4      # of the patch pitch: well inside a patch (patches are ~85 % of it)
SAMPLES_PER_SIDE = 9
# colour-science's 24-patch charts (a test keeps the list true): `check` knows these names
# without importing colour-science, which takes seconds; another name is looked up there.
CHARTS_24 = ("ColorChecker 1976", "ColorChecker 2005", "BabelColor Average",
             "ColorChecker24 - Before November 2014", "ColorChecker24 - After November 2014",
             "babel_average", "cc2005", "ccb2014", "cca2014")
MIN_PHOTO_PX = 64                 # a side shorter than this cannot show a chart to sample
MAX_PHOTO_PIXELS = 200_000_000    # beyond any camera: decoded as float it fills gigabytes


@dataclass(frozen=True)
class Params:
    method: str = "Finlayson 2015"   # a key of CORRECTION_METHODS
    degree: int = 3                  # polynomial degree, for Finlayson 2015 and Vandermonde
    linearise: bool = True           # undo the camera's tone curve on the grey ramp first

    def __post_init__(self) -> None:
        check_params(self, counts=("degree",), choices={"method": CORRECTION_METHODS})
        if self.degree > MAX_DEGREE.get(self.method, self.degree):
            raise ValueError(f"degree must be at most {MAX_DEGREE[self.method]} for method "
                             f"{self.method!r}, got {self.degree}")


# --- Correction registry ---------------------------------------------------------------------

def _colour_kwargs(method: str, degree: int) -> dict[str, Any]:
    if method == "Cheung 2004":
        return {"terms": 3}
    return {"degree": degree}


CORRECTION_METHODS = {
    "Cheung 2004": "3x3 least-squares matrix (terms = 3)",
    "Finlayson 2015": "root-polynomial expansion of the given degree (exposure invariant)",
    "Vandermonde": "Vandermonde polynomial of the given degree",
}
# colour-science defines Finlayson 2015 to degree 4 (22 terms); Vandermonde's 3 d + 1 terms
# must not outnumber the chart's 24 patches. Cheung 2004 takes no degree.
MAX_DEGREE = {"Finlayson 2015": 4, "Vandermonde": 7}


def fit_correction(measured: np.ndarray, reference: np.ndarray, method: str = "Cheung 2004",
                   degree: int = 2) -> np.ndarray:
    """Fit a colour correction from measured to reference patch colours.

    measured, reference : (24, 3) float64, linear Rec.709.
    Returns the colour-science matrix (3, terms) float64 for `apply_correction`.
    """
    import colour

    if method not in CORRECTION_METHODS:
        raise InputError(f"colour method {method!r} is unknown; choose one of "
                         f"{sorted(CORRECTION_METHODS)}")
    return np.asarray(colour.characterisation.matrix_colour_correction(
        measured, reference, method=method, **_colour_kwargs(method, degree)), np.float64)


def polynomial_terms(method: str, degree: int) -> int:
    """How many terms the method's expansion has: the fewest patches a fit can use."""
    import colour

    if method not in CORRECTION_METHODS:
        raise InputError(f"colour method {method!r} is unknown; choose one of "
                         f"{sorted(CORRECTION_METHODS)}")
    return int(colour.characterisation.polynomial_expansion(
        np.ones(3), method=method, **_colour_kwargs(method, degree)).shape[-1])


def apply_correction(rgb: np.ndarray, matrix: np.ndarray, method: str = "Cheung 2004",
                     degree: int = 2) -> np.ndarray:
    """Apply a correction from `fit_correction` to (..., 3) linear RGB; same shape, float32."""
    import colour

    out = colour.characterisation.apply_matrix_colour_correction(
        np.asarray(rgb, np.float64), matrix, method=method, **_colour_kwargs(method, degree))
    return np.asarray(out, np.float32)


# --- Grey-ramp linearisation ---------------------------------------------------------------

NEUTRAL_PATCHES = slice(18, 24)      # patches 19..24: white to black
CLIP_LEVEL = 0.98                    # a channel whose brightest pixel reaches this (linear, of
                                     # 1.0) may be clipped there


def clipped_patches(image: Image, measured: np.ndarray) -> np.ndarray:
    """(24, 3) bool: the patch channels the camera clipped, their median at the photo's
    ceiling in that channel (within 0.1 %: at least half of the patch's samples are the
    image's brightest value there, which an unclipped patch's are not) where that ceiling is
    the top of a display encoding (linear 1.0; CLIP_LEVEL). A dim photo's brightest patch is
    not clipped, nor can clipping be told in scene-linear float photos brighter than 1."""
    ceiling = np.asarray(image, np.float64).reshape(-1, 3).max(axis=0)
    at_top = (ceiling >= CLIP_LEVEL) & (ceiling <= 1.0 + 1e-3)
    return (np.asarray(measured) >= ceiling * (1.0 - 1e-3)) & at_top


def fit_grey_ramp(measured: np.ndarray, reference: np.ndarray,
                  clipped: np.ndarray | None = None) -> list[tuple[list, list]]:
    """Per-channel tone curve taking the measured grey ramp onto the reference one.

    A camera's response is rarely the encoding it claims (a gamma off, a soft shoulder); a
    matrix cannot undo a curve. The six neutral patches give six points of the curve per
    channel; it is interpolated piecewise linearly in log-log space (a local power law) and
    extended with the end slopes. clipped (24, 3) bool (`clipped_patches`), given: those patch
    channels are left out. Returns per channel (log measured knots, log reference knots),
    strictly increasing, for `apply_grey_ramp`.
    """
    curves = []
    neutral = np.arange(24)[NEUTRAL_PATCHES]
    for c in range(3):
        rows = neutral if clipped is None else neutral[~np.asarray(clipped)[neutral, c]]
        m = np.log(np.maximum(measured[rows, c], 1e-6))
        r = np.log(np.maximum(reference[rows, c], 1e-6))
        order = np.argsort(m)
        m, r = m[order], r[order]
        # Clipped or noisy patches can tie or invert: keep a strictly increasing subset.
        keep = np.r_[True, (np.diff(m) > 1e-4)] & np.r_[True, np.diff(r) > 0]
        m, r = m[keep], r[keep]
        if len(m) < 2:
            raise InputError("chart: the grey patches (19-24) are all alike; the chart is "
                             "over- or under-exposed or not a ColorChecker: fix the exposure "
                             "or set params colour.linearise = false")
        curves.append((m.tolist(), r.tolist()))
    return curves


def apply_grey_ramp(rgb: np.ndarray, curves: list[tuple[list, list]]) -> np.ndarray:
    """Apply `fit_grey_ramp` curves to (..., 3) linear RGB; same shape, float32."""
    rgb = np.asarray(rgb)
    out = np.empty(rgb.shape, np.float32)
    for c, (m, r) in enumerate(curves):
        m, r = np.asarray(m), np.asarray(r)
        x = np.log(np.maximum(rgb[..., c], 1e-6)).astype(np.float64)
        y = np.interp(x, m, r)
        lo_slope = (r[1] - r[0]) / (m[1] - m[0])
        hi_slope = (r[-1] - r[-2]) / (m[-1] - m[-2])
        y = np.where(x < m[0], r[0] + (x - m[0]) * lo_slope, y)
        y = np.where(x > m[-1], r[-1] + (x - m[-1]) * hi_slope, y)
        # Exactly black stays black (log of 0 was clamped above).
        out[..., c] = np.where(rgb[..., c] > 0, np.exp(y), 0.0)
    return out


# --- Reference and error -------------------------------------------------------------------

def reference_rgb(chart: str) -> np.ndarray:
    """The chart's 24 reference colours, (24, 3) float64, linear Rec.709 (D65, Bradford)."""
    import colour

    if chart not in colour.CCS_COLOURCHECKERS:
        raise InputError(f"session [camera] chart {chart!r} is unknown; use a colour-science "
                         f"chart name such as 'ColorChecker24 - After November 2014'")
    cc = colour.CCS_COLOURCHECKERS[chart]
    xyY = np.array(list(cc.data.values()), np.float64)
    if len(xyY) != 24:
        raise InputError(f"session [camera] chart {chart!r} has {len(xyY)} patches; "
                         f"only 24-patch charts are supported")
    return np.asarray(colour.XYZ_to_RGB(colour.xyY_to_XYZ(xyY), "sRGB", illuminant=cc.illuminant,
                                        chromatic_adaptation_transform="Bradford",
                                        apply_cctf_encoding=False), np.float64)


def delta_e2000(rgb_a: np.ndarray, rgb_b: np.ndarray) -> np.ndarray:
    """CIE 2000 colour difference of (..., 3) linear Rec.709 colours, via Lab under D65."""
    import colour

    d65 = colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]

    def lab(rgb: np.ndarray) -> np.ndarray:
        xyz = colour.RGB_to_XYZ(np.asarray(rgb, np.float64), "sRGB", apply_cctf_decoding=False)
        return colour.XYZ_to_Lab(xyz, d65)

    return np.asarray(colour.delta_E(lab(rgb_a), lab(rgb_b), method="CIE 2000"), np.float64)


# --- Decoding ----------------------------------------------------------------------------------

def known_colour_spaces() -> list[str]:
    """Names and aliases of OpenImageIO's OCIO colour spaces."""
    return list(_colour_spaces())


@functools.lru_cache(maxsize=1)
def _colour_spaces() -> tuple[str, ...]:
    # Loading the config takes ~0.1 s: once per process, not once per photo.
    import OpenImageIO as oiio

    cfg = oiio.ColorConfig()
    names = list(cfg.getColorSpaceNames())
    for name in list(names):
        names += list(cfg.getAliases(name))
    return tuple(names)


def check_encoding(encoding: str) -> None:
    """InputError unless ``encoding`` is a colour space (or alias) of OpenImageIO's config."""
    if not isinstance(encoding, str) or encoding not in _colour_spaces():
        raise InputError(f"session [camera] encoding {encoding!r} is not an OCIO colour space "
                         f"of OpenImageIO's config; use e.g. 'srgb_display', 'lin_rec709_scene', "
                         f"'g22_rec709' or 'lin_ap1' (run `oiiotool --colorconfiginfo` for all)")


def open_photo(path: Path, label: str) -> Any:
    """OpenImageIO's ImageInput on a photo, checked to be RGB or RGBA; the caller closes it.
    InputError names the photo (``label``) when it does not open or is CMYK or grey."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise InputError(f"{label}: OpenImageIO cannot read it ({_one_line(oiio.geterror())}); "
                         f"export the photo as TIFF, PNG, JPEG or EXR")
    try:
        spec = inp.spec()
        attrs = {a.name: a.value for a in spec.extra_attribs}
        cmyk = (tuple(spec.channelnames[:4]) == ("C", "M", "Y", "K")
                or attrs.get("tiff:PhotometricInterpretation") == 5
                or any(k.endswith("ColorSpace") and str(v).upper() == "CMYK"
                       for k, v in attrs.items()))
        if cmyk:
            raise InputError(f"{label}: CMYK photo; a camera photo is RGB: re-export it as RGB "
                             f"(e.g. 16-bit TIFF in the declared encoding)")
        if spec.nchannels < 3:
            kind = "greyscale" if spec.nchannels == 1 else "grey + alpha"
            raise InputError(f"{label}: 3 channels expected, got {spec.nchannels} ({kind}); "
                             f"re-export the photo as RGB")
    except BaseException:
        inp.close()
        raise
    return inp


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def read_photo(path: Path, encoding: str, name: str | None = None) -> Image:
    """Read a photo with OpenImageIO and convert it from ``encoding`` to lin_rec709_scene.

    path     : any file OpenImageIO reads; RGB or RGBA (alpha dropped), any bit depth.
    encoding : an OCIO colour space name or alias of OpenImageIO's config ("srgb_display").
    name     : how to name the file in messages (default: the path).
    Returns (h, w, 3) float32, linear Rec.709, row 0 at the top.
    """
    import OpenImageIO as oiio

    label = name or str(path)
    check_encoding(encoding)
    inp = open_photo(path, label)
    try:
        spec = inp.spec()
        pixels = inp.read_image(0, 0, 0, 3, "float")
        if pixels is None:
            raise InputError(f"{label}: cannot decode pixels ({_one_line(inp.geterror())}); "
                             f"re-export the photo")
    finally:
        inp.close()
    pixels = np.asarray(pixels, np.float32).reshape(spec.height, spec.width, 3)
    if encoding in ("lin_rec709_scene", "lin_rec709", "lin_srgb", "Linear Rec.709 (sRGB)"):
        return np.ascontiguousarray(pixels)
    buf = oiio.ImageBuf(oiio.ImageSpec(spec.width, spec.height, 3, "float"))
    buf.set_pixels(oiio.ROI(), pixels)
    out = oiio.ImageBufAlgo.colorconvert(buf, encoding, WORKING_SPACE)
    if out.has_error:
        raise InputError(f"{label}: cannot convert from {encoding!r} to {WORKING_SPACE} "
                         f"({out.geterror().strip()}); check session [camera] encoding")
    return np.ascontiguousarray(out.get_pixels("float").reshape(spec.height, spec.width, 3))


# --- Chart geometry ------------------------------------------------------------------------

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
    grid = np.array([[k % GRID_COLUMNS, k // GRID_COLUMNS]
                     for k in range(GRID_COLUMNS * GRID_ROWS)], np.float64)
    return _apply_h(h, grid)


def _apply_h(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.c_[pts, np.ones(len(pts))] @ h.T
    return p[:, :2] / p[:, 2:3]


def patch_pixels(corners_px: np.ndarray, width: int, height: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The pixels each patch is sampled at: columns and rows (24, 81) int, patch order 1..24.

    corners_px : (4, 2) float, x = column, y = row: centres of patches 1, 6, 24, 19.
    Raises InputError if a patch leaves a width x height photo.
    """
    h = homography(CORNER_GRID, corners_px)
    offsets = (np.linspace(-0.5, 0.5, SAMPLES_PER_SIDE) * INNER_FRACTION)
    ox, oy = np.meshgrid(offsets, offsets)
    lattice = np.c_[ox.ravel(), oy.ravel()]
    cols, rows = [], []
    for k in range(24):
        with np.errstate(all="ignore"):     # corners on one line: no homography, refused below
            pts = _apply_h(h, lattice + [k % GRID_COLUMNS, k // GRID_COLUMNS])
        inside = np.isfinite(pts).all() and np.all(np.rint(pts) >= 0) \
            and np.rint(pts[:, 0]).max() < width and np.rint(pts[:, 1]).max() < height
        if not inside:
            raise InputError(f"chart patch {k + 1} lies outside the photo ({width}x{height}); "
                             f"check session [camera] chart_corners_px")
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
        for turn in (0, 2):   # the chart and the same chart turned 180 deg
            order = np.roll(centres, -turn, axis=0)
            candidates.append(order)
            candidates.append(order[[1, 0, 3, 2]])   # mirrored reading, for a flipped image
    return candidates


class NoChartFound(InputError):
    """No chart in a photo (an InputError: a viseme's photo may then take the neutral's)."""


def find_chart(image: Image, reference: np.ndarray, name: str) -> np.ndarray:
    """Corners (4, 2) of the chart in a linear image, found automatically; NoChartFound if none.

    The orientation is the one whose 3 x 3 (Cheung 2004) fit leaves the least mean dE2000.
    """
    display = srgb_encode(image)
    best, best_err = None, np.inf
    for corners in detect_chart(display):
        try:
            measured = sample_patches(image, corners)
        except InputError:
            continue
        matrix = fit_correction(measured, reference, "Cheung 2004")
        err = float(delta_e2000(apply_correction(measured, matrix), reference).mean())
        if err < best_err:
            best, best_err = corners, err
    if best is None:
        raise NoChartFound(f"{name}: no 24-patch colour chart found; make sure the whole chart "
                           f"is in the photo, or give its corners in session [camera] "
                           f"chart_corners_px = [[x, y] of patch 1, 6, 24, 19 centres]")
    return best


# --- The whole correction ------------------------------------------------------------------

def correct_photo(image: Image, chart: str, method: str, degree: int,
                  corners_px: np.ndarray | None, name: str = "photo",
                  linearise: bool = True) -> tuple[Image, dict]:
    """Find the chart, fit the correction and apply it.

    image : (h, w, 3) float32 linear Rec.709 (from `read_photo`).
    Returns the corrected image (h, w, 3) float32 and the report (plain JSON data).
    """
    reference = reference_rgb(chart)
    if corners_px is None:
        corners = find_chart(image, reference, name)
        found_by = "colour-checker-detection segmentation"
    else:
        corners = np.asarray(corners_px, np.float64)
        if corners.shape != (4, 2):
            raise InputError(f"session [camera] chart_corners_px: 4 [x, y] pairs expected "
                             f"(centres of patches 1, 6, 24, 19), got shape {corners.shape}")
        found_by = "session chart_corners_px"
    measured = sample_patches(image, corners)
    before = delta_e2000(measured, reference)
    clipped = clipped_patches(image, measured)
    usable = ~clipped.any(axis=1)
    terms = polynomial_terms(method, degree)
    if usable.sum() < terms:
        raise InputError(f"{name}: {int((~usable).sum())} of the chart's 24 patches are clipped "
                         f"(patches {[int(k) + 1 for k in np.flatnonzero(~usable)]}), too many for "
                         f"colour method {method!r} with {terms} terms; expose the photo less or "
                         f"choose a lower params colour.degree")
    curves = fit_grey_ramp(measured, reference, clipped) if linearise else None
    if curves is not None:
        ramped = apply_grey_ramp(measured, curves).astype(np.float64)
        image = apply_grey_ramp(image, curves)
    else:
        ramped = measured
    matrix = fit_correction(ramped[usable], reference[usable], method, degree)
    corrected_patches = apply_correction(ramped, matrix, method, degree).astype(np.float64)
    after = delta_e2000(corrected_patches, reference)
    corrected = apply_correction(image, matrix, method, degree)
    names = _patch_names(chart)
    report = {
        "method": method,
        "degree": degree if method != "Cheung 2004" else None,
        "chart": chart,
        "chart_found_by": found_by,
        "chart_corners_px": np.round(corners, 3).tolist(),
        "matrix": np.round(matrix, 9).tolist(),
        "grey_ramp": None if curves is None else [
            {"log_measured": np.round(m, 6).tolist(), "log_reference": np.round(r, 6).tolist()}
            for m, r in curves],
        "colour_space": WORKING_SPACE,
        "patches": [{"patch": k + 1, "name": names[k],
                     "measured_rgb": np.round(measured[k], 6).tolist(),
                     "reference_rgb": np.round(reference[k], 6).tolist(),
                     "de2000_before": round(float(before[k]), 4),
                     "de2000_after": round(float(after[k]), 4),
                     "clipped_channels": [int(c) for c in np.flatnonzero(clipped[k])]}
                    for k in range(24)],
        "clipped_patches": [int(k) + 1 for k in np.flatnonzero(~usable)],
        "de2000_before": {"mean": round(float(before.mean()), 4),
                          "max": round(float(before.max()), 4)},
        "de2000_after": {"mean": round(float(after[usable].mean()), 4),
                         "max": round(float(after[usable].max()), 4)},
        "de2000_after_all": {"mean": round(float(after.mean()), 4),
                             "max": round(float(after.max()), 4)},
    }
    return corrected, report


def apply_report(image: Image, report: dict) -> Image:
    """A correction fitted on another photo (its colour.json `report`) applied to `image`
    (h, w, 3) linear: its grey ramp, then its matrix."""
    curves = report.get("grey_ramp")
    if curves:
        image = apply_grey_ramp(image, [(c["log_measured"], c["log_reference"]) for c in curves])
    return apply_correction(image, np.asarray(report["matrix"], np.float64), report["method"],
                            report["degree"] or 1)


def borrowed_report(report: dict, source: str) -> dict:
    """The report of a photo corrected with `report`'s correction, fitted on photo `source`:
    the correction and its fit on that chart, and where it came from."""
    keep = ("method", "degree", "chart", "matrix", "grey_ramp", "colour_space",
            "de2000_before", "de2000_after", "de2000_after_all", "clipped_patches")
    return {**{k: report[k] for k in keep if k in report},
            "chart_found_by": None, "correction_from": source}


def _patch_names(chart: str) -> list[str]:
    import colour

    return list(colour.CCS_COLOURCHECKERS[chart].data)


# --- Checks before anything runs ---------------------------------------------------------------

def chart_corners(value: Any) -> np.ndarray | None:
    """session [camera] chart_corners_px as (4, 2) float64 pixels, None when empty (find the
    chart); InputError for anything but 4 [x, y] pairs of finite numbers."""
    if isinstance(value, (list, tuple)) and len(value) == 0:
        return None
    number = (lambda c: isinstance(c, (int, float)) and not isinstance(c, bool)
              and math.isfinite(c))
    if not (isinstance(value, (list, tuple)) and len(value) == 4
            and all(isinstance(p, (list, tuple)) and len(p) == 2 and all(map(number, p))
                    for p in value)):
        raise InputError(f"session [camera] chart_corners_px: 4 [x, y] pairs expected (centres "
                         f"of patches 1, 6, 24, 19 in the photo's pixels, finite numbers), got "
                         f"{value!r}; fix them, or write [] to find the chart automatically")
    return np.asarray(value, np.float64)


def check_chart(chart: str) -> None:
    """InputError unless ``chart`` names a 24-patch chart colour-science knows."""
    if not isinstance(chart, str):
        raise InputError(f"session [camera] chart {chart!r} is not a chart name; use e.g. "
                         f"'ColorChecker24 - After November 2014'")
    if chart not in CHARTS_24:
        reference_rgb(chart)


def check_photo(path: Path, label: str) -> tuple[int, int]:
    """Open a photo as `read_photo` does and read its last row, which a file cut short lacks
    (a full decode would cost ten times more); returns (width, height). InputError names the
    photo: unreadable, not RGB(A), an implausible size, cut short."""
    inp = open_photo(path, label)
    try:
        spec = inp.spec()
        width, height = spec.width, spec.height
        if min(width, height) < MIN_PHOTO_PX or width * height > MAX_PHOTO_PIXELS:
            raise InputError(f"{label}: {width}x{height} pixels is not a plausible photo (at "
                             f"least {MIN_PHOTO_PX} a side, at most {MAX_PHOTO_PIXELS // 10**6} "
                             f"megapixels); export the camera's photo at its own size")
        last = inp.read_scanlines(0, 0, height - 1, height, 0, 0, 3, "float")
        error = _one_line(inp.geterror())     # read, so OpenImageIO has none pending at exit
        if last is None:
            raise InputError(f"{label}: cannot decode its pixels ({error or 'no data'}); the "
                             f"file is cut short or damaged: re-export or re-transfer the photo")
    finally:
        inp.close()
    return width, height


def check(inputs: Mapping[str, Path | str | None], setting: Callable[[str], Any],
          params: Params) -> None:
    """Before anything runs (one viseme's photo): the photo opens, is RGB(A), of a plausible
    size and complete; [camera] encoding, chart and chart_corners_px are usable, every patch
    inside the photo. Cheap: no full decode, no chart detection, no colour-science import for
    the charts it ships."""
    path = inputs.get("photo")
    if path is None:
        raise InputError("session [camera] photos is not set; name the photo files, e.g. "
                         "photos = \"photos/{viseme}.tif\"")
    check_encoding(setting("camera.encoding"))
    check_chart(setting("camera.chart"))
    corners = chart_corners(setting("camera.chart_corners_px"))
    width, height = check_photo(Path(path), Path(path).name)
    if corners is not None:
        try:
            patch_pixels(corners, width, height)
        except InputError as exc:
            raise InputError(f"{Path(path).name}: {exc}") from None


def run(ctx: StageContext, params: Params) -> None:
    path = ctx.input("photo")
    name = f"photo for {ctx.item}" if ctx.item else "photo"
    if path is None:
        raise InputError(f"{name}: session [camera] photos is not set; name the photo files, "
                         f"e.g. photos = \"photos/{{viseme}}.tif\"")
    name = f"{Path(path).name} ({ctx.item})" if ctx.item else Path(path).name
    corners = chart_corners(ctx.setting("camera.chart_corners_px"))
    image = read_photo(Path(path), ctx.setting("camera.encoding"), name)
    neutral = ctx.input("neutral")
    try:
        corrected, report = correct_photo(image, ctx.setting("camera.chart"), params.method,
                                          params.degree, corners, name, params.linearise)
    except NoChartFound as exc:
        if neutral is None:
            raise NoChartFound(f"{exc}; or show the chart in the neutral viseme's photo, whose "
                               f"correction the photos without one then take") from None
        # One session, one studio light: the neutral's correction holds for this photo too.
        source = json.loads(Path(neutral).read_text(encoding="utf-8"))
        corrected = apply_report(image, source)
        report = borrowed_report(source, f"{source['photo']} (the neutral's photo: no chart "
                                         f"found in this one)")
        ctx.log.warning("%s: no chart found; corrected as the neutral's photo", name)
    report["photo"] = Path(path).name
    report["size_wh"] = [int(image.shape[1]), int(image.shape[0])]
    ctx.log.info("dE2000 mean %.2f -> %.2f (%s)", report["de2000_before"]["mean"],
                 report["de2000_after"]["mean"], params.method)
    write_exr(ctx.output("photo_linear"), corrected)
    write_json(ctx.output("report"), report)


STAGE = Stage(name="colour", version=VERSION, params=Params, over="visemes",
              inputs={"photo": "session:camera.photos", "neutral": "colour[neutral].report"},
              outputs={"photo_linear": "photo_linear.exr", "report": "colour.json"},
              settings=("camera.encoding", "camera.chart", "camera.chart_corners_px"),
              publish={"report": "reports/colour/{viseme}.json"},
              tools=("OpenImageIO", "colour-science", "colour-checker-detection"),
              run=run, check=check)
