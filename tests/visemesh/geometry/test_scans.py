"""Scan import: each format, and a corpus of malformed files with their one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline import InputError
from visemesh.formats import write_ply
from visemesh.geometry.scans import orient_normals, read_landmarks, read_scan


@pytest.fixture
def cloud():
    rng = np.random.default_rng(3)
    pts = rng.normal([0, 0, -0.5], [0.06, 0.08, 0.02], (400, 3))
    normals = rng.normal(size=(400, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return pts, normals


def write_ascii_ply(path, pts):
    head = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(pts)}",
        "property float x",
        "property float y",
        "property float z",
        "end_header",
    ]
    path.write_text("\n".join(head + [" ".join(f"{c:.7f}" for c in p) for p in pts]) + "\n")


def test_binary_ply(tmp_path, cloud):
    pts, normals = cloud
    write_ply(tmp_path / "s.ply", pts, normals=normals)
    scan = read_scan(tmp_path / "s.ply")
    assert scan.format == "ply" and scan.points.dtype == np.float64
    np.testing.assert_allclose(scan.points, pts, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(scan.normals, axis=1), 1, atol=1e-5)


def test_ascii_ply(tmp_path, cloud):
    write_ascii_ply(tmp_path / "s.ply", cloud[0])
    np.testing.assert_allclose(read_scan(tmp_path / "s.ply").points, cloud[0], atol=1e-6)


def test_obj_vertices_and_normals(tmp_path, cloud):
    pts, normals = cloud
    lines = [f"v {x} {y} {z}" for x, y, z in pts] + [f"vn {x} {y} {z}" for x, y, z in normals]
    (tmp_path / "s.obj").write_text("# scan\n" + "\n".join(lines) + "\nf 1 2 3\n")
    scan = read_scan(tmp_path / "s.obj")
    np.testing.assert_allclose(scan.points, pts)
    assert scan.normals.shape == pts.shape


@pytest.mark.parametrize("columns", [3, 6])
def test_xyz(tmp_path, cloud, columns):
    table = np.hstack(cloud)[:, :columns]
    np.savetxt(tmp_path / "s.xyz", table, header="x y z", comments="# ")
    scan = read_scan(tmp_path / "s.xyz")
    np.testing.assert_allclose(scan.points, cloud[0])
    assert (scan.normals is None) == (columns == 3)


def test_millimetres_are_refused_with_the_fix_and_accepted_with_units(tmp_path, cloud):
    write_ply(tmp_path / "mm.ply", cloud[0] * 1000)
    with pytest.raises(
        InputError,
        match=r"mm\.ply: the scan spans .* look like millimetres: "
        r'set \[capture\] units = "mm"',
    ):
        read_scan(tmp_path / "mm.ply")
    np.testing.assert_allclose(
        read_scan(tmp_path / "mm.ply", units="mm").points, cloud[0], atol=1e-6
    )


def test_truncated_binary_ply(tmp_path, cloud):
    write_ply(tmp_path / "t.ply", cloud[0])
    data = (tmp_path / "t.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(data[:-50])
    with pytest.raises(InputError, match=r"t\.ply: truncated"):
        read_scan(tmp_path / "t.ply")


def test_missing_file_and_bad_unit(tmp_path):
    with pytest.raises(InputError, match="no such scan file"):
        read_scan(tmp_path / "absent.ply")
    with pytest.raises(InputError, match="not a unit"):
        read_scan(tmp_path / "absent.ply", units="inch")


def test_orient_normals_face_the_scanner(cloud):
    pts, normals = cloud
    out = orient_normals(pts, normals.astype(np.float32), np.zeros(3))
    assert np.all(np.einsum("ij,ij->i", out, -pts) >= 0)
    assert out.dtype == np.float32


def test_bad_landmarks_file(tmp_path):
    bad = tmp_path / "lm.json"
    bad.write_text(json.dumps({"scheme": "ibug68", "points": {"70": [0, 0, 0]}}))
    with pytest.raises(InputError, match="not an iBUG-68 index"):
        read_landmarks(bad)
