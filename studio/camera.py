"""The simulated studio camera: one photo per viseme with a ColorChecker 24 in the frame.

The camera stands beside the scanner and looks at the face; its calibration (`calibration()`,
written as camera.json, OpenCV convention: x_cam = R @ X_scanner + t, x right, y down, z forward,
pixel (0, 0) the centre of the top-left pixel, distortion k1 k2 p1 p2 k3) is exact, so the bake
stage can be measured. A ColorChecker (colour-science's "ColorChecker24 - After November 2014"
reference, 24 patches, 4 x 6) stands right of the face in the same light.

The light is a diffuse dome (no shading: the photo holds albedo times light) of a warm
illuminant (3200 K, not D65); the camera has its own primaries (a cross-talk matrix, not sRGB's),
a response that is not the sRGB curve, and a little sensor noise; the file is then encoded as
sRGB for display (``srgb_display``) in 16 bits. Uncorrected, the chart is many dE2000 off its
reference (`uncorrected_delta_e`), which is what the colour stage corrects.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from studio import subject
from studio.albedo import albedo_uv
from studio.raster import rasterise
from visemesh.texture.images import write_image

WIDTH, HEIGHT = 1024, 768
CHART_NAME = "ColorChecker24 - After November 2014"
ILLUMINANT_CCT_K = 3200
# The camera's own primaries: rows mix the scene's linear Rec.709 channels (cross-talk).
CAMERA_MATRIX = np.array([[0.80, 0.16, 0.04], [0.10, 0.78, 0.12], [0.03, 0.20, 0.77]])
EXPOSURE = 1.05
RESPONSE_GAMMA = 1.12  # the camera's tone curve deviates from sRGB's
NOISE = 0.002  # sensor noise, linear units
BACKDROP = 0.16  # grey studio backdrop, linear reflectance
# The chart: 4 rows x 6 patches of 14 mm at a 16 mm pitch, in the plane z = CHART_Z_M.
CHART_ORIGIN_M = np.array([0.098, -0.040, -0.515])  # centre of patch 1 (top left)
CHART_PITCH_M = 0.016
CHART_PATCH_M = 0.014


@dataclass(frozen=True)
class Calibration:
    """Intrinsics, distortion and pose of the camera (the camera.json contract)."""

    width: int = WIDTH
    height: int = HEIGHT
    fx: float = 1250.0
    fy: float = 1250.0
    cx: float = 517.3
    cy: float = 380.9
    k1: float = -0.09
    k2: float = 0.04
    p1: float = 0.0006
    p2: float = -0.0004
    k3: float = 0.0
    position_m: tuple = (0.06, 0.035, 0.02)  # camera centre, scanner frame
    target_m: tuple = (0.045, -0.02, -0.5)

    @property
    def rotation(self) -> np.ndarray:
        forward = np.subtract(self.target_m, self.position_m)
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 1.0, 0.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        return np.stack([right, down, forward])

    @property
    def translation(self) -> np.ndarray:
        return -self.rotation @ np.asarray(self.position_m)

    def to_json(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "k1": self.k1,
            "k2": self.k2,
            "p1": self.p1,
            "p2": self.p2,
            "k3": self.k3,
            "rotation": [[round(float(v), 12) for v in row] for row in self.rotation],
            "translation": [round(float(v), 12) for v in self.translation],
        }


def calibration() -> Calibration:
    return Calibration()


def project(points: np.ndarray, cal: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV projection with distortion: pixels (n, 2) and camera depth z (n,), metres."""
    cam = points @ cal.rotation.T + cal.translation
    z = cam[:, 2]
    x, y = cam[:, 0] / z, cam[:, 1] / z
    r2 = x * x + y * y
    radial = 1 + cal.k1 * r2 + cal.k2 * r2**2 + cal.k3 * r2**3
    xd = x * radial + 2 * cal.p1 * x * y + cal.p2 * (r2 + 2 * x * x)
    yd = y * radial + cal.p1 * (r2 + 2 * y * y) + 2 * cal.p2 * x * y
    return np.stack([cal.fx * xd + cal.cx, cal.fy * yd + cal.cy], 1), z


@lru_cache(maxsize=1)
def chart_reference() -> np.ndarray:
    """The chart's 24 reference colours, linear Rec.709 (D65, Bradford-adapted), (24, 3)."""
    import colour

    chart = colour.CCS_COLOURCHECKERS[CHART_NAME]
    xyy = np.array(list(chart.data.values()))
    return colour.XYZ_to_RGB(
        colour.xyY_to_XYZ(xyy),
        colour.RGB_COLOURSPACES["ITU-R BT.709"],
        illuminant=chart.illuminant,
        chromatic_adaptation_transform="Bradford",
    )


def chart_patch_centres_m() -> np.ndarray:
    """(24, 3) centres of the patches, scanner frame, row-major from patch 1 (top left)."""
    r, c = np.divmod(np.arange(24), 6)
    return CHART_ORIGIN_M + np.stack([c * CHART_PITCH_M, -r * CHART_PITCH_M, 0 * c], 1)


def _chart_mesh() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Chart card and patches as small triangles: vertices, faces, per-face linear colour."""
    verts, faces, colours = [], [], []
    ref = chart_reference()

    def quad(centre, half_x, half_y, rgb, z_offset, n=6):
        a, b = np.meshgrid(np.linspace(-1, 1, n + 1), np.linspace(-1, 1, n + 1))
        v = np.stack(
            [
                centre[0] + a.ravel() * half_x,
                centre[1] + b.ravel() * half_y,
                np.full(a.size, centre[2] + z_offset),
            ],
            1,
        )
        idx = np.arange(a.size).reshape(n + 1, n + 1)
        q0, q1, q2, q3 = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
        f = np.stack([q0, q1, q2, q0, q2, q3], -1).reshape(-1, 3)
        base = sum(len(x) for x in verts)
        verts.append(v)
        faces.append(f + base)
        colours.append(np.tile(rgb, (len(f), 1)))

    centres = chart_patch_centres_m()
    card_centre = centres.mean(axis=0)
    quad(
        card_centre,
        3 * CHART_PITCH_M + 0.004,
        2 * CHART_PITCH_M + 0.004,
        np.array([0.03, 0.03, 0.03]),
        0.0,
        n=24,
    )
    for i, centre in enumerate(centres):
        quad(centre, CHART_PATCH_M / 2, CHART_PATCH_M / 2, ref[i], 0.0005)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(colours)


def chart_patch_pixels(cal: Calibration | None = None) -> np.ndarray:
    """(24, 2) pixel centres (x = column, y = row) of the chart's patches in every photo."""
    cal = cal or calibration()
    pix, _ = project(chart_patch_centres_m(), cal)
    return pix


def illuminant_rgb() -> np.ndarray:
    """The warm light in linear Rec.709, green = 1."""
    import colour

    xy = colour.CCT_to_xy(ILLUMINANT_CCT_K, method="Kang 2002")
    xyz = colour.xy_to_XYZ(xy)
    rgb = colour.XYZ_to_RGB(
        xyz,
        colour.RGB_COLOURSPACES["ITU-R BT.709"],
        illuminant=None,
        chromatic_adaptation_transform=None,
    )
    return rgb / rgb[1]


def camera_response(linear_scene: np.ndarray) -> np.ndarray:
    """Scene linear Rec.709 light -> what the camera writes, as sRGB-encoded values in [0, 1]."""
    import colour

    raw = np.clip(linear_scene @ CAMERA_MATRIX.T * EXPOSURE, 0, None)
    tone = raw**RESPONSE_GAMMA / (1 + 0.08 * raw)  # not sRGB: gamma and a soft shoulder
    return np.clip(colour.cctf_encoding(np.clip(tone, 0, 1), function="sRGB"), 0, 1)


def photo(viseme: str, cal: Calibration | None = None, seed: int = 0) -> np.ndarray:
    """The photo of one viseme: (HEIGHT, WIDTH, 3) float64 sRGB-encoded values in [0, 1]."""
    cal = cal or calibration()
    g = subject.mesh(viseme)
    cv, cf, ccol = _chart_mesh()
    verts = np.concatenate([g.vertices, cv])
    faces = np.concatenate([g.faces.astype(np.int64), cf + len(g.vertices)])
    pix, z = project(verts, cal)
    r = rasterise(pix, z, faces, cal.width, cal.height)
    albedo = np.full((cal.height, cal.width, 3), BACKDROP)
    covered = r.face >= 0
    n_subject = len(g.faces)
    on_subject = covered & (r.face < n_subject)
    on_chart = covered & (r.face >= n_subject)
    albedo[on_chart] = ccol[r.face[on_chart] - n_subject]
    uv_all = np.concatenate([g.uv.astype(np.float64), np.zeros((len(cv), 2))])
    uv = r.interpolate(faces, uv_all)[on_subject]
    part = g.part[g.faces[r.face[on_subject], 0]]
    albedo[on_subject] = albedo_uv(uv, part, viseme)
    light = albedo * illuminant_rgb() * 0.95
    rng = np.random.default_rng([seed, zlib.crc32(viseme.encode())])
    light = light + rng.normal(0.0, NOISE, light.shape)
    return camera_response(light)


def write_photo(path, image: np.ndarray) -> None:
    """Write a photo as a 16-bit TIFF (or PNG) with OpenImageIO, tagged sRGB."""
    import OpenImageIO as oiio

    data = np.round(np.clip(image, 0, 1) * 65535).astype(np.uint16)
    spec = oiio.ImageSpec(data.shape[1], data.shape[0], 3, oiio.UINT16)
    spec.attribute("oiio:ColorSpace", "sRGB")
    spec.attribute("Software", "visemesh virtual studio")
    spec.attribute("DateTime", "2000:01:01 00:00:00")  # fixed: same bytes every time
    write_image(path, data, spec)


def delta_e_2000(srgb_encoded: np.ndarray, reference_linear: np.ndarray) -> np.ndarray:
    """CIEDE2000 between sRGB-encoded colours and linear Rec.709 references, (n,)."""
    import colour

    space = colour.RGB_COLOURSPACES["ITU-R BT.709"]
    lin = colour.cctf_decoding(np.clip(srgb_encoded, 0, 1), function="sRGB")

    def lab(rgb):
        return colour.XYZ_to_Lab(
            colour.RGB_to_XYZ(rgb, space, illuminant=space.whitepoint), space.whitepoint
        )

    return colour.delta_E(lab(lin), lab(reference_linear), method="CIE 2000")


def uncorrected_delta_e(image: np.ndarray, cal: Calibration | None = None) -> float:
    """Mean dE2000 of the chart's patches as photographed (decoded as sRGB) vs reference."""
    pix = np.round(chart_patch_pixels(cal)).astype(int)
    means = np.array([image[y - 3 : y + 4, x - 3 : x + 4].reshape(-1, 3).mean(0) for x, y in pix])
    return float(delta_e_2000(means, chart_reference()).mean())
