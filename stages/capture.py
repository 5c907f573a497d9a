"""Capture: one raw scan per viseme, from the range finder or from existing scan files.

Inputs:  scans      session:capture.scans     the scan files (PLY, OBJ, XYZ); for source =
                                              "serial" the range finder's takes, written here
         takes      session:capture.takes     optional: the device and settings of each take
         landmarks  session:capture.landmarks optional iBUG-68 landmarks JSON on each scan
Settings: capture.source ("serial" | "files"), capture.scanner_position_m, capture.units;
         capture.port (unkeyed: where the device is, not what it measured)
Outputs: raw_scan   raw_scan.ply   point cloud, float32 metres, normals facing the scanner
                                   (serial: from the range grid; files: the file's, if any)
         scanner    scanner.json   {"position_m": where the scanner stood in the scan's frame,
                                   "device": identity, "settings": resolution, projection, ...}
         landmarks  landmarks.json {"scheme": "ibug68", "points": {...}} (possibly empty)

Method. A scan is primary data: a person cannot be scanned again in the same pose. With source =
"serial" the stage *acquires* (`acquire`): it drives a VMRF/1 range finder
(visemesh/devices/rangefinder.py, visemesh/devices/scanner.py) over any pyserial URL (identify,
set the resolution, scan the pose named after the viseme, transfer the range image in CRC-framed
chunks with resume, verify the whole-scan checksum), back-projects the range image to points in
the scanner frame (scanner at the origin looking down -z), and the engine writes the take into
the session folder (``scans/<viseme>.ply``, its device and settings in
``scans/<viseme>.capture.json``) before anything uses it. A viseme whose scan is there is not
asked of the device again; --recapture asks, and the earlier take is kept under scans/takes/.
Either way the stage then reads the session's files (visemesh/geometry/scans.py), so its key is
their bytes: a moved or copied session finds its cache. source = "files" keeps the files' frame;
scanner.json says where the scanner stood ([capture] scanner_position_m).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline import InputError, Stage, StageContext
from visemesh.devices.scanner import Params, scan_cloud, scan_from_device, take_record
from visemesh.formats import read_ply, write_json, write_ply
from visemesh.geometry.scans import (
    UNITS_M,
    check_scanner_outside,
    orient_normals,
    read_landmarks,
    read_scan,
)

VERSION = 2  # bump when the same inputs and params would give other bytes

SOURCES = ("serial", "files")


def acquire(targets: dict[str, Path], setting, params: Params, item: str) -> str:
    """Scan pose ``item`` on the range finder at [capture] port; write the cloud to
    ``targets["scans"]`` and the take's record to ``targets["takes"]`` (the engine renames
    them into the session folder). Returns what was taken, in words."""
    port = setting("capture.port")
    scan, identity = scan_from_device(port, item, params)
    points, normals = scan_cloud(scan)
    write_ply(targets["scans"], points.astype(np.float32), normals=normals)
    write_json(targets["takes"], take_record(scan, identity, item, params, len(points)))
    return (
        f"took {len(points)} points from {identity['model']} {identity['serial']} on "
        f"{port} ({scan.stream_bytes} bytes in {scan.seconds:.2f} s, "
        f"{scan.retries} retries)"
    )


def read_take(path: Path | None, scan_path: Path) -> dict:
    """scanner.json for a take over serial: its record, or the scanner frame's defaults
    where the record is gone."""
    if path is None:
        return {
            "position_m": [0.0, 0.0, 0.0],
            "source": "serial",
            "device": {"file": Path(scan_path).name, "format": "ply"},
            "settings": {},
        }
    try:
        take = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(
            f"{path}: cannot read the take's record ({exc}); delete it (the scan "
            f"is then read on its own) or take the scan again with "
            f"--recapture"
        ) from None
    position = take.get("position_m") if isinstance(take, dict) else None
    if (
        not isinstance(position, list)
        or len(position) != 3
        or not all(isinstance(c, (int, float)) and np.isfinite(c) for c in position)
    ):
        raise InputError(
            f"{path}: the take's record has no position_m [x, y, z]; delete it or "
            f"take the scan again with --recapture"
        )
    return take


def read_capture(inputs, setting) -> tuple[np.ndarray, np.ndarray | None, dict, float]:
    """The scan a session names, checked: (points (n, 3) float64 metres, normals (n, 3)
    float32 facing the scanner or None, scanner.json, the landmarks' scale to metres)."""
    source = setting("capture.source")
    path = inputs.get("scans")
    if source not in SOURCES:
        raise InputError(f"[capture] source = {source!r}; use one of {', '.join(SOURCES)}")
    if path is None:
        raise InputError(
            '[capture] source = "files" needs [capture] scans, e.g. scans = "scans/{viseme}.ply"'
        )
    if source == "serial":
        # A take of ours: float32 metres with the range grid's normals, kept bit for bit.
        imported = read_scan(path, "m")
        normals = None if imported.normals is None else read_ply(path).normals
        return imported.points, normals, read_take(inputs.get("takes"), path), 1.0
    units = setting("capture.units")
    imported = read_scan(path, units)
    position = np.asarray(setting("capture.scanner_position_m"), np.float64)
    if position.shape != (3,) or not np.isfinite(position).all():
        raise InputError(
            f"[capture] scanner_position_m must be [x, y, z] in metres, got "
            f"{setting('capture.scanner_position_m')!r}"
        )
    points = imported.points
    check_scanner_outside(points, imported.normals, position, path)
    normals = (
        None if imported.normals is None else orient_normals(points, imported.normals, position)
    )
    scanner = {
        "position_m": [float(c) for c in position],
        "source": "files",
        "device": {"file": Path(path).name, "format": imported.format},
        "settings": {"units": units},
        "points": int(len(points)),
    }
    return points, normals, scanner, UNITS_M[units]


def check(inputs, setting, params: Params) -> None:
    """Before anything runs: the scan (unless it is still to be taken), its take's record and
    the landmarks read and check as `run` reads them."""
    scale = UNITS_M.get(setting("capture.units"), 1.0)
    if inputs.get("scans") is not None or setting("capture.source") != "serial":
        scale = read_capture(inputs, setting)[3]
    read_landmarks(inputs.get("landmarks"), scale)


def run(ctx: StageContext, params: Params) -> None:
    inputs = {name: ctx.input(name) for name in ("scans", "takes")}
    points, normals, scanner, scale = read_capture(inputs, ctx.setting)
    ctx.log.info("%s: %d points (%s)", Path(inputs["scans"]).name, len(points), scanner["source"])
    landmarks = read_landmarks(ctx.input("landmarks"), scale)
    write_ply(ctx.output("raw_scan"), points.astype(np.float32), normals=normals)
    write_json(ctx.output("scanner"), scanner)
    write_json(ctx.output("landmarks"), landmarks)


def recover(outputs: dict[str, Path], targets: dict[str, Path]) -> str:
    """A take that lived only in the cache (an entry of capture's VERSION 1, keyed by the
    session): its raw scan and scanner.json are the take's two files, byte for byte."""
    import shutil

    shutil.copyfile(outputs["raw_scan"], targets["scans"])
    shutil.copyfile(outputs["scanner"], targets["takes"])
    return "recovered the take kept only in the cache"


def acquiring(setting) -> bool:
    """A serial session takes the scans it lacks from the range finder."""
    return setting("capture.source") == "serial"


STAGE = Stage(
    name="capture",
    version=VERSION,
    params=Params,
    over="visemes",
    source=True,
    inputs={
        "scans": "session:capture.scans",
        "takes": "session:capture.takes",
        "landmarks": "session:capture.landmarks",
    },
    outputs={"raw_scan": "raw_scan.ply", "scanner": "scanner.json", "landmarks": "landmarks.json"},
    settings=("capture.source", "capture.scanner_position_m", "capture.units"),
    unkeyed=("capture.port",),
    run=run,
    check=check,
    acquire=acquire,
    acquiring=acquiring,
    acquires=("scans", "takes"),
    recover=recover,
)
