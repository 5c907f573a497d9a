"""The range finder protocol and driver against the emulator: round trips and every fault."""

from __future__ import annotations

import os
import zlib

import numpy as np
import pytest

from pipeline import DeviceError
from studio.emulator import Emulator, Fault
from studio.scanner import ScannerGrid
from visemesh.devices import rangefinder as rf

SMALL = ScannerGrid(width=64, height=76, fx=125.0, fy=125.0)


def emulator(**kw) -> Emulator:
    kw.setdefault("grid", SMALL)
    kw.setdefault("chunk_bytes", 256)
    return Emulator(**kw)


def driver(port: str, **kw) -> rf.RangeFinder:
    kw.setdefault("timeout_s", 0.25)
    kw.setdefault("retries", 3)
    return rf.RangeFinder(port, **kw)


def test_frame_round_trip_and_corrupt_frames_are_skipped():
    good = rf.encode_frame(rf.SCAN, 7, rf.pack_text("aa"))
    bad = bytearray(rf.encode_frame(rf.IDENT, 6))
    bad[-1] ^= 0xFF
    buf = bytearray(b"noise" + bytes(bad) + good)
    kind, seq, payload = rf.take_frame(buf)
    assert (kind, seq, rf.unpack_text(payload, 0)[0]) == (rf.SCAN, 7, "aa")
    assert rf.take_frame(buf) is None


@pytest.mark.parametrize("encoding", [rf.ENCODING_RAW, rf.ENCODING_DELTA_ZLIB])
def test_range_encoding_is_lossless(encoding):
    counts = np.random.default_rng(0).integers(0, 65536, (9, 13)).astype(np.uint16)
    counts[0, :4] = [0, 65535, 0, 65535]  # differences that wrap around
    stream = rf.encode_range(counts, encoding)
    assert np.array_equal(rf.decode_range(stream, encoding, 13, 9), counts)
    with pytest.raises(ValueError):
        rf.decode_range(stream[:-2], encoding, 13, 9)


def test_delta_encoding_is_a_fraction_of_raw():
    emu = emulator(grid=ScannerGrid())
    counts = emu.counts("sil")
    ratio = len(rf.encode_range(counts, 1)) / len(rf.encode_range(counts, 0))
    assert ratio < 0.4


def test_socket_round_trip_gives_the_device_scan():
    with emulator() as emu:
        port = emu.start_socket()
        with driver(port) as dev:
            ident = dev.identify()
            assert ident.model.startswith("VM-RF") and ident.protocol == 1
            assert dev.set_resolution(64, 76) == (64, 76)
            scan = dev.scan("aa")
        assert np.array_equal(scan.counts, emu.counts("aa"))
        assert scan.retries == 0 and scan.info.chunks > 3
        assert scan.points == np.count_nonzero(scan.counts) > 1000
        assert scan.crc32 == zlib.crc32(scan.counts.tobytes())


def test_driver_on_a_real_pty():
    with emulator() as emu:
        path = emu.start_pty()
        assert os.path.exists(path)
        with driver(path) as dev:
            dev.identify()
            scan = dev.scan("ou")
        assert np.array_equal(scan.counts, emu.counts("ou"))


def test_unknown_pose_is_refused_clearly():
    with emulator() as emu:
        with driver(emu.start_socket()) as dev:
            with pytest.raises(DeviceError, match="unknown pose 'xyz'"):
                dev.scan("xyz")


@pytest.mark.parametrize("kind", ["drop", "flip", "garbage", "stall", "disconnect"])
def test_transient_fault_is_recovered_and_scan_equals_a_clean_one(kind):
    with emulator(faults=[Fault(kind, chunk=2, stall_s=0.5)]) as emu:
        with driver(emu.start_socket()) as dev:
            dev.identify()
            scan = dev.scan("E")
        assert emu.faults[0].fired == 1
        assert np.array_equal(scan.counts, emu.counts("E"))
        assert scan.retries >= (0 if kind == "garbage" else 1)


def test_transient_fault_on_the_pty_is_recovered():
    with emulator(faults=[Fault("flip", chunk=1), Fault("drop", chunk=3)]) as emu:
        with driver(emu.start_pty()) as dev:
            dev.identify()
            scan = dev.scan("sil")
        assert np.array_equal(scan.counts, emu.counts("sil")) and scan.retries >= 1
        assert [f.fired for f in emu.faults] == [1, 1]


def test_persistent_corruption_ends_in_a_clear_error():
    with emulator(faults=[Fault("flip", chunk=2, times=-1)]) as emu:
        with driver(emu.start_socket()) as dev:
            dev.identify()
            with pytest.raises(DeviceError, match="still corrupt at chunk 2"):
                dev.scan("aa")


def test_device_that_stops_answering():
    with emulator(faults=[Fault("silent", chunk=1)]) as emu:
        with driver(emu.start_socket()) as dev:
            dev.identify()
            with pytest.raises(DeviceError, match="stopped answering at chunk 1"):
                dev.scan("aa")


def test_disconnect_on_a_pty_is_an_error_not_a_partial_scan():
    with emulator(faults=[Fault("disconnect", chunk=1)]) as emu:
        with driver(emu.start_pty()) as dev:
            dev.identify()
            with pytest.raises(DeviceError, match="disconnected|stopped answering"):
                dev.scan("aa")


def test_nothing_at_that_port(tmp_path):
    with pytest.raises(DeviceError, match="nothing answers at this port"):
        driver(str(tmp_path / "ttyUSB9")).open()


def test_silent_port_says_nothing_answers():
    master, slave = os.openpty()
    try:
        with driver(os.ttyname(slave), retries=1) as dev:
            with pytest.raises(DeviceError, match="no reply to IDENT"):
                dev.identify()
    finally:
        os.close(master)
        os.close(slave)


def test_loopback_is_not_a_range_finder():
    with driver("loop://") as dev:
        with pytest.raises(DeviceError, match="not a VMRF range finder"):
            dev.identify()


def test_range_to_points_geometry():
    info = rf.ScanInfo(1, 3, 3, 100.0, 100.0, 1.0, 1.0, 0.001, 0, 18, 18, 1)
    counts = np.zeros((3, 3), np.uint16)
    counts[1, 1] = 500
    counts[0, 2] = 500
    pts, pix = rf.range_to_points(counts, info)
    assert pts.shape == (2, 3)
    np.testing.assert_allclose(pts[0], [0.005, 0.005, -0.5])  # row 0, col 2: up and right
    np.testing.assert_allclose(pts[1], [0.0, 0.0, -0.5])
    normals = rf.grid_normals(counts, info)
    assert normals.dtype == np.float32 and np.all(normals[:, 2] > 0)  # facing the scanner
