"""The session file's sections and keys, with their defaults: the one place defaults live.

Each section is a frozen dataclass; the engine validates session.toml against these (unknown key,
wrong type, missing file) and hands stages the values they declare in ``settings``. A field made
with `session_file` is a path relative to the session folder. docs/design.md documents each key.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline import session_file, setting
from pipeline.session import in_range, not_empty, numbers, one_of
from visemesh.speech.visemes import INVENTORIES

# Kept here rather than imported, so that reading a session file imports no numpy; the
# stages check their own registries match (tests/stages/test_session_schema.py).
INTERPOLATIONS = ("sine", "linear", "cubic", "cohen-massaro")
UNITS = ("m", "cm", "mm")
SOURCES = ("serial", "files")


def chart_corners(value) -> str | None:
    """Empty, or four [x, y] pairs of finite pixel coordinates."""
    if isinstance(value, (list, tuple)) and not value:
        return None
    if (
        isinstance(value, (list, tuple))
        and len(value) == 4
        and all(numbers(2, 0.0)(pair) is None for pair in value)
    ):
        return None
    return "expected [] or four [x, y] pixel positions (patches 1, 6, 24, 19)"


def pronunciation_table(value) -> str | None:
    if isinstance(value, dict) and all(
        isinstance(k, str) and isinstance(v, str) and v.strip() for k, v in value.items()
    ):
        return None
    return 'expected word = "ARPAbet phones" pairs, e.g. yuno = "Y UW N OW"'


@dataclass(frozen=True)
class SessionSection:
    name: str = setting("", doc="folder under out/; default: the session folder's name")
    visemes: str = session_file(
        "mpeg4", builtins=tuple(INVENTORIES), doc="built-in viseme inventory, or a TOML file"
    )


@dataclass(frozen=True)
class CaptureSection:
    source: str = setting(
        "serial", doc='"serial": the range finder; "files": existing scans', check=one_of(*SOURCES)
    )
    port: str = setting("/dev/ttyUSB0", doc="device path or any pyserial URL", check=not_empty)
    scans: str = session_file(
        "scans/{viseme}.ply", doc="scan files; source = serial writes each scan taken there"
    )
    takes: str = session_file(
        "scans/{viseme}.capture.json",
        optional=True,
        doc="the device and settings of each scan taken over serial",
    )
    scanner_position_m: tuple[float, ...] = setting(
        [0.0, 0.0, 0.0], doc="where the scanner stood, scans' frame", check=numbers(3)
    )
    landmarks: str = session_file("", doc="optional 3D landmarks on each scan")
    units: str = setting(
        "m", doc='unit of imported scan coordinates: "m", "cm" or "mm"', check=one_of(*UNITS)
    )


@dataclass(frozen=True)
class CameraSection:
    photos: str = session_file("photos/{viseme}.tif", doc="anything OpenImageIO reads")
    encoding: str = setting(
        "srgb_display", doc="OCIO colour space of the photo files", check=not_empty
    )
    calibration: str = session_file("camera.json", doc="intrinsics + pose in the scanner's frame")
    chart: str = setting(
        "ColorChecker24 - After November 2014", doc="colour-science chart name", check=not_empty
    )
    chart_corners_px: tuple = setting(
        [],
        doc="optional [[x, y] x 4]: centres of chart patches "
        "1, 6, 24, 19 in the photo; empty: found automatically",
        check=chart_corners,
    )


@dataclass(frozen=True)
class TemplateSection:
    mesh: str = session_file("builtin:generic-face", doc="builtin, or an OBJ/PLY")
    landmarks: str = session_file("", doc="landmarks JSON for a user template")


@dataclass(frozen=True)
class SpeechSection:
    audio: str = session_file("speech.wav")
    transcript: str = session_file("", doc="optional; enables forced alignment")
    labels: str = session_file("", doc="optional manual segmentation; otherwise automatic")
    # [speech.pronunciations] word = "Y UW N OW": words the aligner's dictionary lacks.
    pronunciations: dict = field(
        default_factory=dict,
        metadata={"doc": "word -> ARPAbet pronunciation", "check": pronunciation_table},
    )


@dataclass(frozen=True)
class RenderSection:
    fps: int = setting(30, check=in_range(1, 240))
    size: tuple[int, ...] = setting(
        [512, 512], doc="frame width, height in pixels", check=numbers(2, 16, 8192, even=True)
    )
    texture_px: int = setting(
        512, doc="side of the shared texture, pixels", check=in_range(64, 8192)
    )
    interpolation: str = setting(
        "sine", doc="sine | linear | cubic | cohen-massaro", check=one_of(*INTERPOLATIONS)
    )


SESSION_SCHEMA = {
    "session": SessionSection,
    "capture": CaptureSection,
    "camera": CameraSection,
    "template": TemplateSection,
    "speech": SpeechSection,
    "render": RenderSection,
}
