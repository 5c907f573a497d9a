"""The capture stage's run() through StageContext.for_test: serial, files, and failures."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline import DeviceError, InputError, StageContext
from stages import capture
from studio import landmarks, subject
from studio.emulator import Emulator, Fault
from visemesh.formats import read_ply, write_json, write_ply

# stages/__init__ binds the name "capture" to the STAGE; the module is in sys.modules.

PARAMS = capture.Params(width=96, height=114, timeout_s=0.25, retries=2)


def ctx_for(tmp_path, item="aa", **settings):
    base = {
        "capture.source": "serial",
        "capture.scanner_position_m": (0.0, 0.0, 0.0),
        "capture.units": "m",
        "capture.port": "loop://",
    }
    base.update(settings)
    inputs = base.pop("inputs", {})
    return StageContext.for_test(
        capture.STAGE, tmp_path / "out", inputs=inputs, settings=base, item=item
    )


def file_ctx(tmp_path, scan, position=(0.0, 0.0, 0.0), units="m", landmarks=None):
    """A files-source capture of `scan` (a path), the scanner at `position`."""
    return ctx_for(
        tmp_path,
        **{
            "capture.source": "files",
            "capture.units": units,
            "capture.scanner_position_m": position,
            "inputs": {"scans": scan, "landmarks": landmarks},
        },
    )


def serial_capture(tmp_path, port, item="aa", landmarks=None):
    """Take ``item`` from the device at ``port`` as the engine does (acquire writes the take's
    files, then run reads them); returns the take's files."""
    targets = {
        "scans": tmp_path / "scans" / f"{item}.ply",
        "takes": tmp_path / "scans" / f"{item}.capture.json",
    }
    targets["scans"].parent.mkdir(parents=True, exist_ok=True)
    ctx = ctx_for(
        tmp_path, item, **{"capture.port": port, "inputs": {**targets, "landmarks": landmarks}}
    )
    capture.acquire(targets, ctx.setting, PARAMS, item)
    capture.run(ctx, PARAMS)
    return targets


def test_serial_capture_writes_a_verified_scan(tmp_path):
    lm = tmp_path / "aa.landmarks.json"
    write_json(lm, landmarks.landmarks_json("aa"))
    with Emulator() as emu:
        port = emu.start_socket()
        take = serial_capture(tmp_path, port, landmarks=lm)
        counts = emu.counts("aa")
    out = tmp_path / "out"
    ply = read_ply(out / "raw_scan.ply")
    assert len(ply.points) == np.count_nonzero(counts) > 2000
    assert ply.normals is not None and np.all(ply.normals[:, 2] > -0.2)  # toward +z, mostly
    # The cloud lies on the subject: most points within 1 mm of the GT surface.
    from scipy.spatial import cKDTree

    d, _ = cKDTree(subject.mesh("aa").vertices).query(ply.points)
    assert np.median(d) < 0.001
    scanner = json.loads((out / "scanner.json").read_text())
    assert scanner["position_m"] == [0.0, 0.0, 0.0]
    assert scanner["device"]["model"].startswith("VM-RF")
    assert scanner["settings"]["width"] == 96
    written = json.loads((out / "landmarks.json").read_text())
    assert written["scheme"] == "ibug68" and len(written["points"]) == 68
    # The take itself is what the stage read: the raw scan is its bytes, the record its device.
    assert (out / "raw_scan.ply").read_bytes() == take["scans"].read_bytes()
    assert json.loads(take["takes"].read_text()) == scanner


def test_serial_capture_is_deterministic(tmp_path):
    digests = []
    for k in range(2):
        with Emulator() as emu:
            serial_capture(tmp_path / str(k), emu.start_socket())
        digests.append((tmp_path / str(k) / "out" / "raw_scan.ply").read_bytes())
    assert digests[0] == digests[1]


def test_failed_transfer_writes_nothing(tmp_path):
    with Emulator(faults=[Fault("flip", chunk=1, times=-1)], chunk_bytes=512) as emu:
        with pytest.raises(DeviceError, match="still corrupt"):
            serial_capture(tmp_path, emu.start_socket())
    for folder in (tmp_path / "out", tmp_path / "scans"):
        assert not folder.exists() or not any(folder.iterdir())


def test_no_device_is_a_device_error(tmp_path):
    with pytest.raises(DeviceError, match="nothing answers"):
        serial_capture(tmp_path, str(tmp_path / "ttyUSB7"))


def test_files_source_keeps_the_frame_and_orients_normals(tmp_path):
    rng = np.random.default_rng(1)
    pts = rng.normal([0, 0, 0.5], 0.05, (300, 3)) * 1000  # millimetres, +z frame
    normals = np.tile([0, 0, 1.0], (300, 1))
    write_ply(tmp_path / "aa.ply", pts, normals=normals)
    lm = tmp_path / "aa.json"
    lm.write_text(json.dumps({"scheme": "ibug68", "points": {"48": [1.0, 2.0, 500.0]}}))
    ctx = file_ctx(tmp_path, tmp_path / "aa.ply", units="mm", landmarks=lm)
    capture.run(ctx, PARAMS)
    out = tmp_path / "out"
    ply = read_ply(out / "raw_scan.ply")
    np.testing.assert_allclose(ply.points, pts / 1000, atol=1e-6)
    assert np.all(ply.normals[:, 2] < 0)  # flipped to face the scanner at the origin
    assert json.loads((out / "landmarks.json").read_text())["points"] == {"48": [0.001, 0.002, 0.5]}
    assert json.loads((out / "scanner.json").read_text())["source"] == "files"


def test_scanner_position_inside_the_scan_is_bad_input(tmp_path):
    """A scanner position inside the scan's box that the scan does not lie around (here a
    corner of two walls seen from within it): every normal would turn inward, and the fit
    failed as "diverged". A scan that lies around its position is another matter (a
    turntable's, or one exported about its own centre): cleanup finds the face's view."""
    rng = np.random.default_rng(1)
    front = np.c_[rng.uniform(-0.1, 0.1, (400, 2)), np.full(400, 0.1)]
    side = np.c_[np.full(200, 0.1), rng.uniform(-0.1, 0.1, 200), rng.uniform(-0.05, 0.1, 200)]
    pts = np.vstack([front, side])
    write_ply(tmp_path / "aa.ply", pts, normals=np.tile([0, 0, 1.0], (600, 1)))
    ctx = file_ctx(tmp_path, tmp_path / "aa.ply")
    with pytest.raises(
        InputError,
        match=r"aa.ply: the scanner position \[0.0, 0.0, 0.0\] "
        r"lies inside the scan .*set \[capture\] scanner_position_m to where the scanner stood",
    ):
        capture.run(ctx, PARAMS)
    assert not (tmp_path / "out" / "raw_scan.ply").exists()  # nothing half-written
    blob = rng.normal([0, 0, 0], [0.05, 0.06, 0.02], (500, 3))  # around the origin
    write_ply(tmp_path / "around.ply", blob)
    ctx = file_ctx(tmp_path, tmp_path / "around.ply")
    capture.run(ctx, PARAMS)
    assert len(read_ply(tmp_path / "out" / "raw_scan.ply").points) == 500
    ctx = file_ctx(tmp_path, tmp_path / "aa.ply", (0.0, 0.0, 0.6))
    capture.run(ctx, PARAMS)
    assert read_ply(tmp_path / "out" / "raw_scan.ply").normals[:, 2].min() > 0


def test_files_source_without_scans_and_bad_source(tmp_path):
    with pytest.raises(InputError, match="needs \\[capture\\] scans"):
        capture.run(ctx_for(tmp_path, **{"capture.source": "files"}), PARAMS)
    with pytest.raises(InputError, match="use one of serial, files"):
        capture.run(ctx_for(tmp_path, **{"capture.source": "usb"}), PARAMS)


def test_a_serial_session_acquires_its_scans_a_files_session_reads_them():
    assert capture.acquiring({"capture.source": "serial"}.get)
    assert not capture.acquiring({"capture.source": "files"}.get)
    assert capture.STAGE.acquires == ("scans", "takes")
    assert capture.STAGE.source and capture.STAGE.over == "visemes"
    assert "capture.port" in capture.STAGE.unkeyed and "capture.port" not in capture.STAGE.settings
