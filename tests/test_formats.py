"""Shared file formats (stages/formats.py): PLY, OBJ, deterministic npz."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline import InputError
from stages.formats import read_obj, read_ply, write_npz, write_ply


def test_ply_round_trip_binary(tmp_path):
    points = np.random.default_rng(0).random((6, 3))
    write_ply(tmp_path / "a.ply", points, normals=np.ones((6, 3)), faces=[[0, 1, 2], [3, 4, 5]])
    back = read_ply(tmp_path / "a.ply")
    np.testing.assert_allclose(back.points, points.astype(np.float32))
    assert back.faces.tolist() == [[0, 1, 2], [3, 4, 5]]


def test_obj_fans_polygons_and_reads_normals(tmp_path):
    (tmp_path / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
                                    "vn 0 0 1\nvn 0 0 1\nvn 0 0 1\nvn 0 0 1\n"
                                    "f 1/1/1 2/2/2 3/3/3 -1\n")
    obj = read_obj(tmp_path / "m.obj")
    assert obj.points.shape == (4, 3) and obj.normals.shape == (4, 3)
    assert obj.faces.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_obj_errors_name_file_and_line(tmp_path):
    (tmp_path / "bad.obj").write_text("v 0 0 0\nv 1 x 0\n")
    with pytest.raises(InputError, match=r"bad.obj:2: not a number"):
        read_obj(tmp_path / "bad.obj")


def test_npz_same_bytes_twice(tmp_path):
    arrays = {"b": np.arange(5), "a": np.eye(2)}
    write_npz(tmp_path / "1.npz", arrays)
    write_npz(tmp_path / "2.npz", dict(reversed(list(arrays.items()))))
    assert (tmp_path / "1.npz").read_bytes() == (tmp_path / "2.npz").read_bytes()
    with np.load(tmp_path / "1.npz") as z:
        np.testing.assert_array_equal(z["b"], np.arange(5))
