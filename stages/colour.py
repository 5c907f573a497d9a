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
   takes no part in the ramp or the fit: kept in, a white patch clipped in red under a warm
   light bends the ramp's top segment, and bright near-neutral colours (the teeth) come out
   far too red.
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

The code: visemesh.texture.photos (reading and checking photos), chart (finding and sampling
the chart) and correction (the methods, the grey ramp, `correct_photo`).

Cheung, V., Westland, S., Connah, D., Ripamonti, C. (2004). A comparative study of the
characterisation of colour cameras by means of neural networks and polynomial transforms.
Coloration Technology 120, 19-25.
Finlayson, G. D., Mackiewicz, M., Hurlbert, A. (2015). Color Correction Using Root-Polynomial
Regression. IEEE Transactions on Image Processing 24(5), 1460-1470.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline import InputError, Stage, StageContext
from visemesh.formats import write_json
from visemesh.params_check import check_params
from visemesh.texture.chart import NoChartFound, chart_corners, check_chart, patch_pixels
from visemesh.texture.correction import (
    CORRECTION_METHODS,
    MAX_DEGREE,
    apply_report,
    borrowed_report,
    correct_photo,
)
from visemesh.texture.images import write_exr
from visemesh.texture.photos import check_encoding, check_photo, read_photo

VERSION = 4  # bump when the same inputs and params would give other bytes


@dataclass(frozen=True)
class Params:
    method: str = "Finlayson 2015"  # a key of CORRECTION_METHODS
    degree: int = 3  # polynomial degree, for Finlayson 2015 and Vandermonde
    linearise: bool = True  # undo the camera's tone curve on the grey ramp first

    def __post_init__(self) -> None:
        check_params(self, counts=("degree",), choices={"method": CORRECTION_METHODS})
        if self.degree > MAX_DEGREE.get(self.method, self.degree):
            raise ValueError(
                f"degree must be at most {MAX_DEGREE[self.method]} for method "
                f"{self.method!r}, got {self.degree}"
            )


def check(
    inputs: Mapping[str, Path | str | None], setting: Callable[[str], Any], params: Params
) -> None:
    """Before anything runs (one viseme's photo): the photo opens, is RGB(A), of a plausible
    size and complete; [camera] encoding, chart and chart_corners_px are usable, every patch
    inside the photo. Cheap: no full decode, no chart detection, no colour-science import for
    the charts it ships."""
    path = inputs.get("photo")
    if path is None:
        raise InputError(
            "session [camera] photos is not set; name the photo files, e.g. "
            'photos = "photos/{viseme}.tif"'
        )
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
        raise InputError(
            f"{name}: session [camera] photos is not set; name the photo files, "
            f'e.g. photos = "photos/{{viseme}}.tif"'
        )
    name = f"{Path(path).name} ({ctx.item})" if ctx.item else Path(path).name
    corners = chart_corners(ctx.setting("camera.chart_corners_px"))
    image = read_photo(Path(path), ctx.setting("camera.encoding"), name)
    neutral = ctx.input("neutral")
    try:
        corrected, report = correct_photo(
            image,
            ctx.setting("camera.chart"),
            params.method,
            params.degree,
            corners,
            name,
            params.linearise,
        )
    except NoChartFound as exc:
        if neutral is None:
            raise NoChartFound(
                f"{exc}; or show the chart in the neutral viseme's photo, whose "
                f"correction the photos without one then take"
            ) from None
        # One session, one studio light: the neutral's correction holds for this photo too.
        source = json.loads(Path(neutral).read_text(encoding="utf-8"))
        corrected = apply_report(image, source)
        report = borrowed_report(
            source, f"{source['photo']} (the neutral's photo: no chart found in this one)"
        )
        ctx.log.warning("%s: no chart found; corrected as the neutral's photo", name)
    report["photo"] = Path(path).name
    report["size_wh"] = [int(image.shape[1]), int(image.shape[0])]
    ctx.log.info(
        "dE2000 mean %.2f -> %.2f (%s)",
        report["de2000_before"]["mean"],
        report["de2000_after"]["mean"],
        params.method,
    )
    write_exr(ctx.output("photo_linear"), corrected)
    write_json(ctx.output("report"), report)


STAGE = Stage(
    name="colour",
    version=VERSION,
    params=Params,
    over="visemes",
    inputs={"photo": "session:camera.photos", "neutral": "colour[neutral].report"},
    outputs={"photo_linear": "photo_linear.exr", "report": "colour.json"},
    settings=("camera.encoding", "camera.chart", "camera.chart_corners_px"),
    publish={"report": "reports/colour/{viseme}.json"},
    tools=("OpenImageIO", "colour-science", "colour-checker-detection"),
    run=run,
    check=check,
)
