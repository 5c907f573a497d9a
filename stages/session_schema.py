"""The session file's sections and keys, with their defaults: the one place defaults live.

Each section is a frozen dataclass; the engine validates session.toml against these (unknown key,
wrong type, missing file) and hands stages the values they declare in ``settings``. A field made
with `session_file` is a path relative to the session folder. DESIGN.md documents each key.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from pipeline import session_file, setting

from .visemes import INVENTORIES


@dataclass(frozen=True)
class SessionSection:
    name: str = setting("", doc="folder under out/; default: the session folder's name")
    visemes: str = session_file("mpeg4", builtins=tuple(INVENTORIES),
                                doc="built-in viseme inventory, or a TOML file")


@dataclass(frozen=True)
class CaptureSection:
    source: str = setting("serial", doc='"serial": the range finder; "files": existing scans')
    port: str = setting("/dev/ttyUSB0", doc="device path or any pyserial URL")
    scans: str = session_file("scans/{viseme}.ply", doc="scan files, for source = files")
    scanner_position_m: tuple[float, ...] = setting([0.0, 0.0, 0.0],
                                                    doc="where the scanner stood, scans' frame")
    landmarks: str = session_file("", doc="optional 3D landmarks on each scan")
    units: str = setting("m", doc='unit of imported scan coordinates: "m", "cm" or "mm"')


@dataclass(frozen=True)
class CameraSection:
    photos: str = session_file("photos/{viseme}.tif", doc="anything OpenImageIO reads")
    encoding: str = setting("srgb_display", doc="OCIO colour space of the photo files")
    calibration: str = session_file("camera.json", doc="intrinsics + pose in the scanner's frame")
    chart: str = setting("ColorChecker24 - After November 2014", doc="colour-science chart name")
    chart_corners_px: tuple = setting([], doc="optional [[x, y] x 4]: centres of chart patches "
                                      "1, 6, 24, 19 in the photo; empty: found automatically")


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
    pronunciations: dict = field(default_factory=dict,
                                 metadata={"doc": "word -> ARPAbet pronunciation"})


@dataclass(frozen=True)
class RenderSection:
    fps: int = setting(30)
    size: tuple[int, ...] = setting([512, 512], doc="frame width, height in pixels")
    texture_px: int = setting(512)
    interpolation: str = setting("sine", doc="sine | linear | cubic | cohen-massaro")


SESSION_SCHEMA = {
    "session": SessionSection,
    "capture": CaptureSection,
    "camera": CameraSection,
    "template": TemplateSection,
    "speech": SpeechSection,
    "render": RenderSection,
}
