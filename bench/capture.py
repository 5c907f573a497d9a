"""Capture benchmarks (issue 3): range-finder throughput over a pty at 921600 baud against the
line rate (target >= 90 %), and the time to build the demo session (target < 20 s).

    .venv/bin/python bench/capture.py [--skip-build]

The emulator paces its output at the line rate (10 bits a byte, 8N1), as a real serial line
would; a pty by itself has none. Throughput counts the range stream's bytes (the scan's
payload) over the wall time of SCAN + SEND + END, with the range image pre-rendered so the
emulator's rendering of the subject is not counted as line time.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from studio.emulator import Emulator  # noqa: E402
from visemesh.devices import rangefinder as rf  # noqa: E402

BAUD = 921600


def throughput(encoding: int, pose: str = "aa") -> tuple[float, int, float]:
    with Emulator(baudrate=BAUD, encoding=encoding) as emu:
        port = emu.start_pty()
        emu.counts(pose)  # render the subject before the clock starts
        with rf.RangeFinder(port, baudrate=BAUD, timeout_s=2.0) as dev:
            dev.identify()
            t0 = time.perf_counter()
            scan = dev.scan(pose)
            seconds = time.perf_counter() - t0
    return scan.stream_bytes / seconds, scan.stream_bytes, seconds


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--skip-build", action="store_true")
    args = ap.parse_args()
    line = BAUD / 10
    for name, enc in (("raw u16", rf.ENCODING_RAW), ("delta+zlib", rf.ENCODING_DELTA_ZLIB)):
        rate, nbytes, seconds = throughput(enc)
        print(
            f"pty {BAUD} baud, {name:10s}: {nbytes:7d} B in {seconds:5.2f} s = "
            f"{rate / 1000:6.1f} kB/s, {rate / line:6.1%} of the line rate "
            f"{line / 1000:.1f} kB/s (target >= 90 %)"
        )
    points = 256 * 304
    print(
        f"  (a 256x304 range image as float32 XYZ would be {points * 12 / 1000:.0f} kB, "
        f"{points * 12 / line:.1f} s on this line)"
    )
    if not args.skip_build:
        from studio.demo import build_session

        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            build_session(Path(tmp) / "demo")
            seconds = time.perf_counter() - t0
        print(f"demo session build: {seconds:.1f} s (target < 20 s, ratio {seconds / 20:.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
