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


def _ply(header: list[str], body: bytes, fmt: str = "binary_little_endian") -> bytes:
    return ("\n".join(["ply", f"format {fmt} 1.0", *header, "end_header"]) + "\n").encode() + body


def test_ply_faces_beside_colours_and_polygons_are_read(tmp_path):
    """MeshLab and scanner software write a face's colour (or texture coordinates) beside its
    corners; quads and other polygons become triangle fans."""
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0]], np.float32) * 0.01
    head = ["element vertex 5", "property float x", "property float y", "property float z",
            "element face 2", "property list uchar int vertex_indices",
            "property uchar red", "property uchar green", "property uchar blue"]
    tri = np.empty(1, [("n", "u1"), ("i", "<i4", (3,)), ("rgb", "u1", (3,))])
    tri["n"], tri["i"], tri["rgb"] = 3, [1, 4, 2], [9, 9, 9]
    quad = np.empty(1, [("n", "u1"), ("i", "<i4", (4,)), ("rgb", "u1", (3,))])
    quad["n"], quad["i"], quad["rgb"] = 4, [0, 1, 2, 3], [7, 7, 7]
    # all triangles (one read), then a triangle and a quad (record by record)
    for faces, expect in ((tri.tobytes() * 2, [[1, 4, 2], [1, 4, 2]]),
                          (tri.tobytes() + quad.tobytes(), [[1, 4, 2], [0, 1, 2], [0, 2, 3]])):
        path = tmp_path / "m.ply"
        path.write_bytes(_ply(head, v.tobytes() + faces))
        ply = read_ply(path)
        np.testing.assert_allclose(ply.points, v, atol=1e-7)
        assert ply.faces.tolist() == expect
    big = tri.astype([("n", "u1"), ("i", ">i4", (3,)), ("rgb", "u1", (3,))])
    path.write_bytes(_ply(head, v.astype(">f4").tobytes() + big.tobytes() * 2,
                          "binary_big_endian"))
    assert read_ply(path).faces.tolist() == [[1, 4, 2], [1, 4, 2]]
    text = ("\n".join(" ".join(map(str, r)) for r in v.tolist())
            + "\n3 1 4 2 9 9 9\n4 0 1 2 3 7 7 7\n")
    path.write_bytes(_ply(head, text.encode(), "ascii"))
    assert read_ply(path).faces.tolist() == [[1, 4, 2], [0, 1, 2], [0, 2, 3]]
    path.write_bytes(_ply(head, v.tobytes() + tri.tobytes() + quad.tobytes()[:9]))
    with pytest.raises(InputError, match="m.ply: truncated: the face element runs past"):
        read_ply(path)
