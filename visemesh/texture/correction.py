"""Colour correction against a chart: the correction methods (colour-science's Cheung 2004,
Finlayson 2015, Vandermonde), the grey-ramp linearisation, dE2000, and the whole correction of
a photo (`correct_photo`), or of another photo with the same correction (`apply_report`).

Cheung, V., Westland, S., Connah, D., Ripamonti, C. (2004). A comparative study of the
characterisation of colour cameras by means of neural networks and polynomial transforms.
Coloration Technology 120, 19-25.
Finlayson, G. D., Mackiewicz, M., Hurlbert, A. (2015). Color Correction Using Root-Polynomial
Regression. IEEE Transactions on Image Processing 24(5), 1460-1470.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pipeline import InputError
from visemesh.formats import Image
from visemesh.texture.chart import (
    NoChartFound,
    detect_chart,
    patch_names,
    reference_rgb,
    sample_patches,
)
from visemesh.texture.images import srgb_encode
from visemesh.texture.photos import WORKING_SPACE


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


def fit_correction(
    measured: np.ndarray, reference: np.ndarray, method: str = "Cheung 2004", degree: int = 2
) -> np.ndarray:
    """Fit a colour correction from measured to reference patch colours.

    measured, reference : (24, 3) float64, linear Rec.709.
    Returns the colour-science matrix (3, terms) float64 for `apply_correction`.
    """
    import colour

    if method not in CORRECTION_METHODS:
        raise InputError(
            f"colour method {method!r} is unknown; choose one of {sorted(CORRECTION_METHODS)}"
        )
    return np.asarray(
        colour.characterisation.matrix_colour_correction(
            measured, reference, method=method, **_colour_kwargs(method, degree)
        ),
        np.float64,
    )


def polynomial_terms(method: str, degree: int) -> int:
    """How many terms the method's expansion has: the fewest patches a fit can use."""
    import colour

    if method not in CORRECTION_METHODS:
        raise InputError(
            f"colour method {method!r} is unknown; choose one of {sorted(CORRECTION_METHODS)}"
        )
    return int(
        colour.characterisation.polynomial_expansion(
            np.ones(3), method=method, **_colour_kwargs(method, degree)
        ).shape[-1]
    )


def apply_correction(
    rgb: np.ndarray, matrix: np.ndarray, method: str = "Cheung 2004", degree: int = 2
) -> np.ndarray:
    """Apply a correction from `fit_correction` to (..., 3) linear RGB; same shape, float32."""
    import colour

    out = colour.characterisation.apply_matrix_colour_correction(
        np.asarray(rgb, np.float64), matrix, method=method, **_colour_kwargs(method, degree)
    )
    return np.asarray(out, np.float32)


NEUTRAL_PATCHES = slice(18, 24)  # patches 19..24: white to black
CLIP_LEVEL = 0.98  # a channel whose brightest pixel reaches this (linear, of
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


def fit_grey_ramp(
    measured: np.ndarray, reference: np.ndarray, clipped: np.ndarray | None = None
) -> list[tuple[list, list]]:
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
            raise InputError(
                "chart: the grey patches (19-24) are all alike; the chart is "
                "over- or under-exposed or not a ColorChecker: fix the exposure "
                "or set params colour.linearise = false"
            )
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


def delta_e2000(rgb_a: np.ndarray, rgb_b: np.ndarray) -> np.ndarray:
    """CIE 2000 colour difference of (..., 3) linear Rec.709 colours, via Lab under D65."""
    import colour

    d65 = colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]

    def lab(rgb: np.ndarray) -> np.ndarray:
        xyz = colour.RGB_to_XYZ(np.asarray(rgb, np.float64), "sRGB", apply_cctf_decoding=False)
        return colour.XYZ_to_Lab(xyz, d65)

    return np.asarray(colour.delta_E(lab(rgb_a), lab(rgb_b), method="CIE 2000"), np.float64)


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
        raise NoChartFound(
            f"{name}: no 24-patch colour chart found; make sure the whole chart "
            f"is in the photo, or give its corners in session [camera] "
            f"chart_corners_px = [[x, y] of patch 1, 6, 24, 19 centres]"
        )
    return best


def correct_photo(
    image: Image,
    chart: str,
    method: str,
    degree: int,
    corners_px: np.ndarray | None,
    name: str = "photo",
    linearise: bool = True,
) -> tuple[Image, dict]:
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
            raise InputError(
                f"session [camera] chart_corners_px: 4 [x, y] pairs expected "
                f"(centres of patches 1, 6, 24, 19), got shape {corners.shape}"
            )
        found_by = "session chart_corners_px"
    measured = sample_patches(image, corners)
    before = delta_e2000(measured, reference)
    clipped = clipped_patches(image, measured)
    usable = ~clipped.any(axis=1)
    terms = polynomial_terms(method, degree)
    if usable.sum() < terms:
        raise InputError(
            f"{name}: {int((~usable).sum())} of the chart's 24 patches are clipped "
            f"(patches {[int(k) + 1 for k in np.flatnonzero(~usable)]}), too many for "
            f"colour method {method!r} with {terms} terms; expose the photo less or "
            f"choose a lower params colour.degree"
        )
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
    names = patch_names(chart)
    report = {
        "method": method,
        "degree": degree if method != "Cheung 2004" else None,
        "chart": chart,
        "chart_found_by": found_by,
        "chart_corners_px": np.round(corners, 3).tolist(),
        "matrix": np.round(matrix, 9).tolist(),
        "grey_ramp": None
        if curves is None
        else [
            {"log_measured": np.round(m, 6).tolist(), "log_reference": np.round(r, 6).tolist()}
            for m, r in curves
        ],
        "colour_space": WORKING_SPACE,
        "patches": [
            {
                "patch": k + 1,
                "name": names[k],
                "measured_rgb": np.round(measured[k], 6).tolist(),
                "reference_rgb": np.round(reference[k], 6).tolist(),
                "de2000_before": round(float(before[k]), 4),
                "de2000_after": round(float(after[k]), 4),
                "clipped_channels": [int(c) for c in np.flatnonzero(clipped[k])],
            }
            for k in range(24)
        ],
        "clipped_patches": [int(k) + 1 for k in np.flatnonzero(~usable)],
        "de2000_before": {
            "mean": round(float(before.mean()), 4),
            "max": round(float(before.max()), 4),
        },
        "de2000_after": {
            "mean": round(float(after[usable].mean()), 4),
            "max": round(float(after[usable].max()), 4),
        },
        "de2000_after_all": {
            "mean": round(float(after.mean()), 4),
            "max": round(float(after.max()), 4),
        },
    }
    return corrected, report


def apply_report(image: Image, report: dict) -> Image:
    """A correction fitted on another photo (its colour.json `report`) applied to `image`
    (h, w, 3) linear: its grey ramp, then its matrix."""
    curves = report.get("grey_ramp")
    if curves:
        image = apply_grey_ramp(image, [(c["log_measured"], c["log_reference"]) for c in curves])
    return apply_correction(
        image, np.asarray(report["matrix"], np.float64), report["method"], report["degree"] or 1
    )


def borrowed_report(report: dict, source: str) -> dict:
    """The report of a photo corrected with `report`'s correction, fitted on photo `source`:
    the correction and its fit on that chart, and where it came from."""
    keep = (
        "method",
        "degree",
        "chart",
        "matrix",
        "grey_ramp",
        "colour_space",
        "de2000_before",
        "de2000_after",
        "de2000_after_all",
        "clipped_patches",
    )
    return {
        **{k: report[k] for k in keep if k in report},
        "chart_found_by": None,
        "correction_from": source,
    }
