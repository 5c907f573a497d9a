"""Capture: one raw scan per viseme, from the range finder or from existing scan files.

Inputs:  scans      session:capture.scans     scan files, for source = "files" (PLY, OBJ, XYZ)
         landmarks  session:capture.landmarks optional iBUG-68 landmarks JSON on each scan
Settings: capture.source ("serial" | "files"), capture.scanner_position_m, capture.units;
         capture.port (unkeyed: where the device is, not what it measured)
Outputs: raw_scan   raw_scan.ply   point cloud, float32 metres, normals facing the scanner
                                   (serial: from the range grid; files: the file's, if any)
         scanner    scanner.json   {"position_m": where the scanner stood in the scan's frame,
                                   "device": identity, "settings": resolution, projection, ...}
         landmarks  landmarks.json {"scheme": "ibug68", "points": {...}} (possibly empty)

Method. source = "serial" drives a VMRF/1 range finder (stages/rangefinder.py) over any pyserial
URL: identify, set the resolution, scan the pose named after the viseme, transfer the range
image in CRC-framed chunks with resume, verify the whole-scan checksum, and back-project the
range image to points in the scanner frame (scanner at the origin looking down -z). Nothing is
written unless the scan is complete and verified. source = "files" reads the session's files
(stages/scan_import.py) and keeps their frame; scanner.json says where the scanner stood.
capture is a source stage (DESIGN.md): it runs when it has no entry or on --recapture.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import DeviceError, InputError, Stage, StageContext

from .formats import write_json, write_ply
from .rangefinder import RangeFinder, Scan, grid_normals, range_to_points
from .scan_import import UNITS_M, check_scanner_outside, orient_normals, read_scan

VERSION = 1

SOURCES = ("serial", "files")


@dataclass(frozen=True)
class Params:
    width: int = 256                 # range grid the device is asked for, pixels
    height: int = 304
    baudrate: int = 921600
    timeout_s: float = 1.0           # longest silence tolerated on any protocol step
    retries: int = 5                 # attempts per step without progress


# One device per port: the mapped capture items may run in parallel, in threads of this process
# or in other processes (--scheduler processes, local-cluster), but a serial line carries one
# conversation at a time. An flock(2) on a lock file named after the port serialises both:
# flock treats each open() as its own lock holder, threads included, and the kernel drops the
# lock if the holder dies. The lock waits at most PORT_WAIT_S, then says who to blame.
PORT_WAIT_S = 600.0
_POLL_S = 0.05


def port_lock_path(port: str) -> Path:
    """The lock file of a port: in the temp folder, named by a hash of the resolved port."""
    name = port
    if "://" not in port:
        name = os.path.realpath(port)       # /dev/serial/by-id/... and /dev/ttyUSB0 are one
    digest = hashlib.sha1(name.encode("utf-8")).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / f"visemesh-port-{digest}.lock"


@contextmanager
def port_lock(port: str, wait_s: float = PORT_WAIT_S):
    """Hold the port exclusively across threads and processes of this machine.

    Raises DeviceError if another holder keeps it longer than ``wait_s`` seconds.
    """
    path = port_lock_path(port)
    with open(path, "a+b") as handle:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    raise DeviceError(
                        f"{port}: still in use by another capture after {wait_s:.0f} s (lock "
                        f"{path}); wait for it to finish or stop the process that holds "
                        f"the port") from None
                time.sleep(_POLL_S)
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def scan_from_device(port: str, pose: str, params: Params) -> tuple[Scan, dict]:
    """Identify the range finder at ``port`` and scan ``pose``: (verified scan, identity dict)."""
    with port_lock(port):
        with RangeFinder(port, baudrate=params.baudrate, timeout_s=params.timeout_s,
                         retries=params.retries) as device:
            identity = device.identify()
            device.set_resolution(params.width, params.height)
            scan = device.scan(pose)
    return scan, {"model": identity.model, "serial": identity.serial,
                  "firmware": identity.firmware, "protocol": identity.protocol}


def scan_cloud(scan: Scan) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 3) float64 metres and normals (n, 3) float32 of a range-image scan."""
    points, _ = range_to_points(scan.counts, scan.info)
    return points, grid_normals(scan.counts, scan.info)


def read_landmarks(path: Path | None, scale: float = 1.0) -> dict:
    """A landmarks JSON (contract: {"scheme": "ibug68", "points": {"48": [x, y, z]}}), checked
    and scaled to metres; None gives an empty set."""
    if path is None:
        return {"scheme": "ibug68", "points": {}}
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read the landmarks ({exc}); write JSON like "
                         f'{{"scheme": "ibug68", "points": {{"48": [x, y, z]}}}}') from None
    if not isinstance(data, dict) or data.get("scheme") != "ibug68":
        raise InputError(f"{path}: landmarks scheme must be \"ibug68\", got "
                         f"{data.get('scheme') if isinstance(data, dict) else data!r}")
    points = data.get("points", {})
    out = {}
    for key in sorted(points, key=lambda k: int(k) if str(k).isdigit() else -1):
        value = points[key]
        if not (str(key).isdigit() and 0 <= int(key) < 68):
            raise InputError(f"{path}: landmark {key!r} is not an iBUG-68 index 0..67")
        if (not isinstance(value, list) or len(value) != 3
                or not all(isinstance(c, (int, float)) and np.isfinite(c) for c in value)):
            raise InputError(f"{path}: landmark {key} must be [x, y, z] finite numbers, "
                             f"got {value!r}")
        out[str(int(key))] = [float(c) * scale for c in value]
    return {"scheme": "ibug68", "points": out}


def run(ctx: StageContext, params: Params) -> None:
    source = ctx.setting("capture.source")
    pose = ctx.item
    if source == "serial":
        port = ctx.setting("capture.port")
        scan, identity = scan_from_device(port, pose, params)
        points, normals = scan_cloud(scan)
        ctx.log.info("%s: %d points, %d bytes in %.2fs, %d retries", port, scan.points,
                     scan.stream_bytes, scan.seconds, scan.retries)
        info = scan.info
        scanner = {"position_m": [0.0, 0.0, 0.0], "source": "serial", "device": identity,
                   "settings": {"width": info.width, "height": info.height, "fx": info.fx,
                                "fy": info.fy, "cx": info.cx, "cy": info.cy,
                                "depth_unit_m": info.depth_unit_m, "encoding": info.encoding,
                                "baudrate": params.baudrate, "pose": pose},
                   "points": int(len(points)), "scan_crc32": f"{scan.crc32:08x}"}
        scale = 1.0
    elif source == "files":
        units = ctx.setting("capture.units")
        path = ctx.input("scans")
        if path is None:
            raise InputError(f"capture[{pose}]: [capture] source = \"files\" needs [capture] "
                             f"scans, e.g. scans = \"scans/{{viseme}}.ply\"")
        imported = read_scan(path, units)
        position = np.asarray(ctx.setting("capture.scanner_position_m"), np.float64)
        if position.shape != (3,) or not np.isfinite(position).all():
            raise InputError(f"[capture] scanner_position_m must be [x, y, z] in metres, got "
                             f"{ctx.setting('capture.scanner_position_m')!r}")
        points = imported.points
        check_scanner_outside(points, imported.normals, position, path)
        normals = (None if imported.normals is None
                   else orient_normals(points, imported.normals, position))
        scanner = {"position_m": [float(c) for c in position], "source": "files",
                   "device": {"file": Path(path).name, "format": imported.format},
                   "settings": {"units": units}, "points": int(len(points))}
        scale = UNITS_M[units]
        ctx.log.info("%s: %d points (%s)", Path(path).name, len(points), imported.format)
    else:
        raise InputError(f"[capture] source = {source!r}; use one of {', '.join(SOURCES)}")
    landmarks = read_landmarks(ctx.input("landmarks"), scale)
    # Written only now: the scan is complete and verified, or an error was raised above.
    write_ply(ctx.output("raw_scan"), points.astype(np.float32), normals=normals)
    write_json(ctx.output("scanner"), scanner)
    write_json(ctx.output("landmarks"), landmarks)


def uses(setting) -> list[str]:
    """The scan files are needed only for source = "files"; landmarks are optional for both."""
    return ["scans", "landmarks"] if setting("capture.source") == "files" else ["landmarks"]


STAGE = Stage(name="capture", version=VERSION, params=Params, over="visemes", source=True,
              inputs={"scans": "session:capture.scans", "landmarks": "session:capture.landmarks"},
              outputs={"raw_scan": "raw_scan.ply", "scanner": "scanner.json",
                       "landmarks": "landmarks.json"},
              settings=("capture.source", "capture.scanner_position_m", "capture.units"),
              unkeyed=("capture.port",), uses=uses, run=run)
