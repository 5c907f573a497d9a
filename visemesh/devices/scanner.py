"""Taking a scan from the range finder: the port's lock, one take, its point cloud and record.

`scan_from_device` holds the port (`port_lock`, one conversation per serial line across the
threads and processes of this machine), identifies the VMRF/1 range finder
(`visemesh.devices.rangefinder`), sets the resolution and scans a pose; `scan_cloud`
back-projects the range image to points in the scanner frame (scanner at the origin looking
down -z); `take_record` is what the session keeps of the take.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import DeviceError
from visemesh.devices.rangefinder import RangeFinder, Scan, grid_normals, range_to_points
from visemesh.params_check import check_params


@dataclass(frozen=True)
class Params:
    width: int = 256  # range grid the device is asked for, pixels
    height: int = 304
    baudrate: int = 921600
    timeout_s: float = 1.0  # longest silence tolerated on any protocol step
    retries: int = 5  # attempts per step without progress

    def __post_init__(self) -> None:
        # the protocol sends the resolution as two unsigned 16-bit numbers
        check_params(
            self,
            counts=("baudrate",),
            non_negative=("retries",),
            positive=("timeout_s",),
            ranges={"width": (1, 65535), "height": (1, 65535)},
        )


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
        name = os.path.realpath(port)  # /dev/serial/by-id/... and /dev/ttyUSB0 are one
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
                        f"the port"
                    ) from None
                time.sleep(_POLL_S)
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def scan_from_device(port: str, pose: str, params: Params) -> tuple[Scan, dict]:
    """Identify the range finder at ``port`` and scan ``pose``: (verified scan, identity dict)."""
    with port_lock(port):
        with RangeFinder(
            port, baudrate=params.baudrate, timeout_s=params.timeout_s, retries=params.retries
        ) as device:
            identity = device.identify()
            device.set_resolution(params.width, params.height)
            scan = device.scan(pose)
    return scan, {
        "model": identity.model,
        "serial": identity.serial,
        "firmware": identity.firmware,
        "protocol": identity.protocol,
    }


def scan_cloud(scan: Scan) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 3) float64 metres and normals (n, 3) float32 of a range-image scan."""
    points, _ = range_to_points(scan.counts, scan.info)
    return points, grid_normals(scan.counts, scan.info)


def take_record(scan: Scan, identity: dict, pose: str, params: Params, points: int) -> dict:
    """What scans/<viseme>.capture.json keeps of a take, and scanner.json repeats: the device,
    its settings and the scan's checksum. No port and no clock: the same take gives the same
    bytes."""
    info = scan.info
    return {
        "position_m": [0.0, 0.0, 0.0],
        "source": "serial",
        "device": identity,
        "settings": {
            "width": info.width,
            "height": info.height,
            "fx": info.fx,
            "fy": info.fy,
            "cx": info.cx,
            "cy": info.cy,
            "depth_unit_m": info.depth_unit_m,
            "encoding": info.encoding,
            "baudrate": params.baudrate,
            "pose": pose,
        },
        "points": int(points),
        "scan_crc32": f"{scan.crc32:08x}",
    }
