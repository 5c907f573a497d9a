"""Shared file formats (stages/formats.py): PLY, OBJ, deterministic npz."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import InputError
from visemesh.formats import read_ply, write_npz, write_ply
from visemesh.geometry.obj import read_obj


def test_ply_round_trip_binary(tmp_path):
    points = np.random.default_rng(0).random((6, 3))
    write_ply(tmp_path / "a.ply", points, normals=np.ones((6, 3)), faces=[[0, 1, 2], [3, 4, 5]])
    back = read_ply(tmp_path / "a.ply")
    np.testing.assert_allclose(back.points, points.astype(np.float32))
    assert back.faces.tolist() == [[0, 1, 2], [3, 4, 5]]


def test_obj_fans_polygons_and_reads_normals(tmp_path):
    (tmp_path / "m.obj").write_text(
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
        "vn 0 0 1\nvn 0 0 1\nvn 0 0 1\nvn 0 0 1\n"
        "f 1/1/1 2/2/2 3/3/3 -1\n"
    )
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
    head = [
        "element vertex 5",
        "property float x",
        "property float y",
        "property float z",
        "element face 2",
        "property list uchar int vertex_indices",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
    ]
    tri = np.empty(1, [("n", "u1"), ("i", "<i4", (3,)), ("rgb", "u1", (3,))])
    tri["n"], tri["i"], tri["rgb"] = 3, [1, 4, 2], [9, 9, 9]
    quad = np.empty(1, [("n", "u1"), ("i", "<i4", (4,)), ("rgb", "u1", (3,))])
    quad["n"], quad["i"], quad["rgb"] = 4, [0, 1, 2, 3], [7, 7, 7]
    # all triangles (one read), then a triangle and a quad (record by record)
    for faces, expect in (
        (tri.tobytes() * 2, [[1, 4, 2], [1, 4, 2]]),
        (tri.tobytes() + quad.tobytes(), [[1, 4, 2], [0, 1, 2], [0, 2, 3]]),
    ):
        path = tmp_path / "m.ply"
        path.write_bytes(_ply(head, v.tobytes() + faces))
        ply = read_ply(path)
        np.testing.assert_allclose(ply.points, v, atol=1e-7)
        assert ply.faces.tolist() == expect
    big = tri.astype([("n", "u1"), ("i", ">i4", (3,)), ("rgb", "u1", (3,))])
    path.write_bytes(_ply(head, v.astype(">f4").tobytes() + big.tobytes() * 2, "binary_big_endian"))
    assert read_ply(path).faces.tolist() == [[1, 4, 2], [1, 4, 2]]
    text = (
        "\n".join(" ".join(map(str, r)) for r in v.tolist()) + "\n3 1 4 2 9 9 9\n4 0 1 2 3 7 7 7\n"
    )
    path.write_bytes(_ply(head, text.encode(), "ascii"))
    assert read_ply(path).faces.tolist() == [[1, 4, 2], [0, 1, 2], [0, 2, 3]]
    path.write_bytes(_ply(head, v.tobytes() + tri.tobytes() + quad.tobytes()[:9]))
    with pytest.raises(InputError, match="m.ply: truncated: the face element runs past"):
        read_ply(path)


# --- Malformed scan files: one-line InputErrors naming the file -------------------------------

XYZ = ["property float x", "property float y", "property float z"]
CLOUD = np.random.default_rng(5).normal([0, 0, -0.5], [0.06, 0.08, 0.02], (200, 3))
BINARY = CLOUD.astype("<f4").tobytes()
FACE = ["element face 1", "property list uchar int vertex_indices"]


def _binary(header: list[str], body: bytes = BINARY) -> bytes:
    return _ply(["element vertex 200", *header], body)


def _ascii(header: list[str], rows: str) -> bytes:
    return _ply(header, rows.encode(), "ascii")


MALFORMED = {
    "count.ply": (_ply(["element vertex 20k59", *XYZ], BINARY), "is not 'element <name> <count>'"),
    "quad.ply": (_binary(["property quad x", *XYZ[1:]]), "unknown property type 'quad'"),
    "noformat.ply": (
        b"ply\nelement vertex 200\n" + "\n".join(XYZ).encode() + b"\nend_header\n" + BINARY,
        "no format line",
    ),
    "format.ply": (
        _ply(["element vertex 200", *XYZ], BINARY, "binary_middle_endian"),
        "unsupported PLY format 'binary_middle_endian'",
    ),
    "listcount.ply": (
        _binary([*XYZ, "element face 1", "property list float int vertex_indices"]),
        "has float counts",
    ),
    "listitems.ply": (
        _binary([*XYZ, "element face 1", "property list uchar double vertex_indices"]),
        "double items",
    ),
    "listwords.ply": (
        _binary([*XYZ, "element face 1", "property list uchar vertex_indices"]),
        "is not 'property <type> <name>'",
    ),
    "noname.ply": (_binary(["property float"]), "is not 'property <type> <name>'"),
    "twice.ply": (_binary([*XYZ, "property float x"]), "a second property 'x'"),
    "noz.ply": (_binary(XYZ[:2]), "no vertex element with x, y, z"),
    "nofaces.ply": (
        _binary([*XYZ, "element face 1", "property uchar flags"], BINARY + b"\0"),
        "face element has no vertex_indices list",
    ),
    "orphan.ply": (_ply([*XYZ, "element vertex 200"], BINARY), "a property before any element"),
    "keyword.ply": (_binary([*XYZ, "colour red"]), "unknown keyword 'colour'"),
    "emptyelement.ply": (_binary([*XYZ, "element extra 3"]), "has 3 rows but no properties"),
    "truncated.ply": (_ply(["element vertex 2000", *XYZ], BINARY), "truncated: vertex needs"),
    "truncfaces.ply": (_binary([*XYZ, *FACE]), "truncated: the face element"),
    "facerange.ply": (
        _binary([*XYZ, *FACE], BINARY + b"\3" + np.array([0, 1, 999], "<i4").tobytes()),
        "a face names vertex 999, the file has 200",
    ),
    "facesign.ply": (
        _binary(
            [*XYZ, "element face 1", "property list char int vertex_indices"], BINARY + b"\xff"
        ),
        "a face list has length -1",
    ),
    "nan.ply": (
        _binary(XYZ, BINARY[:-4] + np.float32("nan").tobytes()),
        r"1 vertices have NaN or infinite coordinates \(first: vertex 199\)",
    ),
    "zero.ply": (_ply(["element vertex 0", *XYZ], b""), "no points"),
    "binaryheader.ply": (
        b"ply\nformat ascii 1.0\n\xff\xfe\x00\x01\nelement vertex 1\nend_header\n0 0 0\n",
        "header line 3: not text",
    ),
    "garbage.ply": (b"ply\n" + bytes(range(256)) * 4, "not a PLY file"),
    "noend.ply": (b"ply\nformat ascii 1.0\nelement vertex 1\n", "not a PLY file"),
    "asciiwords.ply": (
        _ascii(["element vertex 2", *XYZ], "0 0 0\n1 x 1\n"),
        r"vertex row 2: not a number in '1 x 1'",
    ),
    "asciicols.ply": (
        _ascii(["element vertex 2", *XYZ], "0 0 0\n1 1\n"),
        "vertex row 2 has 2 values, the header declares 3",
    ),
    "asciiuchar.ply": (
        _ascii(["element vertex 1", *XYZ, "property uchar red"], "0 0 0 300\n"),
        "red = 300 is not a uchar",
    ),
    "asciishort.ply": (_ascii(["element vertex 3", *XYZ], "0 0 0\n"), "truncated: vertex has 3"),
    "asciiinf.ply": (_ascii(["element vertex 1", *XYZ], "0 1e999 0\n"), "NaN or infinite"),
    "asciiface.ply": (
        _ascii(["element vertex 3", *XYZ, *FACE], "0 0 0\n1 0 0\n0 1 0\n3 0 1\n"),
        "face row 1 does not match",
    ),
    "empty.ply": (b"", "the file is empty"),
    "words.obj": (b"v 0 0 -0.5\n" * 200 + b"v 0 zero 0\n", r"words\.obj:201: not a number"),
    "short.obj": (b"v 0 0 -0.5\n" * 200 + b"v 0 0\n", "'v' line has 2 numbers"),
    "nan.obj": (b"v 0 0 -0.5\n" * 200 + b"v nan 0 0\n", r"nan\.obj:201: NaN or infinite"),
    "face.obj": (b"v 0 0 -0.5\n" * 200 + b"f 1 2 999\n", r"a vertex outside 1\.\.200"),
    "faceword.obj": (b"v 0 0 -0.5\n" * 200 + b"f 1 a 3\n", "a face index is not an integer"),
    "garbage.obj": (bytes(range(256)) * 4, "no vertices"),
    "empty.obj": (b"", "the file is empty"),
    "garbage.xyz": (bytes(range(256)) * 4, "columns, expected 3"),
    "nan.xyz": (b"0 0 -0.5\n" * 200 + b"0 inf 0\n", "NaN or infinite"),
    "empty.xyz": (b"# nothing\n\n", "no points"),
    "nanfirst.xyz": (b"0 0 -0.5\n" * 200 + b"nan 0 0\n", "NaN or infinite coordinates"),
    "inf.obj": (b"v 0 0 -0.5\n" * 200 + b"v inf 0 0\n", "NaN or infinite coordinates"),
    "cols.xyz": (b"0 0 -0.5\n0 0\n", r"cols\.xyz:2: 2 columns, expected 3"),
    "mixed.xyz": (b"0 0 -0.5\n0 0 -0.5 0 0 1\n", "6 columns where earlier lines have 3"),
    "words.xyz": (b"0 0 -0.5\nx y z\n", "not a number"),
    "novert.obj": (b"# no vertices\nf 1 2 3\n", "no vertices"),
    "few.xyz": (b"0 0 -0.5\n" * 10, "only 10 points"),
    "scan.stl": (b"solid x", "unknown scan format"),
    "notply.ply": (b"hello world", "not a PLY file"),
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_scan_files_are_one_line_input_errors(tmp_path, name):
    from visemesh.geometry.scans import read_scan

    data, message = MALFORMED[name]
    (tmp_path / name).write_bytes(data)
    with pytest.raises(InputError, match=message) as info:
        read_scan(tmp_path / name)
    text = str(info.value)
    assert text.startswith(str(tmp_path / name)) and "\n" not in text
    assert "; " in text.split(name, 1)[1], "the message says how to fix it"


def _mutations(data: bytes, rng: np.random.Generator, count: int):
    """Damaged copies of `data`: bytes flipped, cut, inserted, tokens replaced."""
    tokens = [
        b"nan",
        b"inf",
        b"-1",
        b"99999999999999999999",
        b"1e400",
        b"x",
        b"",
        b"list",
        b"quad",
        b"\xff\xfe",
        b"\n",
    ]
    for _ in range(count):
        b = bytearray(data)
        for _ in range(int(rng.integers(1, 4))):
            i = int(rng.integers(0, max(1, len(b))))
            op = int(rng.integers(0, 4))
            if op == 0 and b:
                b[i] = int(rng.integers(0, 256))
            elif op == 1:
                del b[i:]
            elif op == 2:
                b[i:i] = rng.integers(0, 256, int(rng.integers(1, 8)), np.uint8).tobytes()
            else:
                head = min(len(b), max(b.find(b"end_header"), 0) + 100)
                j = int(rng.integers(0, max(1, head)))
                b[j : j + int(rng.integers(0, 6))] = tokens[int(rng.integers(0, len(tokens)))]
        yield bytes(b)


def test_damaged_files_give_only_input_errors(tmp_path):
    """A seeded fuzz: whatever the damage, the readers return or raise a one-line InputError
    naming the file, never another exception."""
    from visemesh.geometry.scans import read_scan

    faces = np.random.default_rng(1).integers(0, 200, (40, 3))
    write_ply(
        tmp_path / "seed.ply",
        CLOUD,
        normals=np.ones((200, 3)) / np.sqrt(3),
        colors=np.full((200, 3), 9),
        faces=faces,
    )
    rows = "\n".join(" ".join(f"{c:.5f}" for c in p) for p in CLOUD)
    seeds = {
        "b.ply": (tmp_path / "seed.ply").read_bytes(),
        "a.ply": _ascii(["element vertex 200", *XYZ, *FACE], rows + "\n3 0 1 2\n"),
        "m.obj": ("\n".join(f"v {x} {y} {z}" for x, y, z in CLOUD) + "\nf 1 2 3 4\n").encode(),
        "s.xyz": rows.encode(),
    }
    rng = np.random.default_rng(0)
    for name, data in seeds.items():
        for damaged in _mutations(data, rng, 150):
            path = tmp_path / name
            path.write_bytes(damaged)
            readers = (read_scan, read_obj if name.endswith(".obj") else read_ply)
            for reader in readers[:1] if name.endswith(".xyz") else readers:
                try:
                    reader(path)
                except InputError as exc:
                    assert name in str(exc) and "\n" not in str(exc), str(exc)


def test_ply_with_no_faces_declared_or_float_lists_reads(tmp_path):
    """`element face 0` (a cloud from mesh software) and a face's texture coordinates as a
    float list, in ASCII, are valid files."""
    path = tmp_path / "c.ply"
    path.write_bytes(_binary([*XYZ, *FACE[:1], FACE[1]]).replace(b"face 1", b"face 0"))
    ply = read_ply(path)
    assert ply.points.shape == (200, 3) and ply.faces.shape == (0, 3)
    path.write_bytes(
        _ascii(
            [
                "element vertex 3",
                *XYZ,
                "element face 1",
                "property list uchar int vertex_indices",
                "property list uchar float texcoord",
            ],
            "0 0 0\n1 0 0\n0 1 0\n3 0 1 2 6 0 0 1 0 0 1\n",
        )
    )
    assert read_ply(path).faces.tolist() == [[0, 1, 2]]


def test_obj_normals_follow_the_faces_indices_not_the_order(tmp_path):
    """A valid OBJ may list its normals in any order: `f v//vn` says which is whose."""
    (tmp_path / "m.obj").write_text(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 1 0\nvn 0 0 1\nvn 1 0 0\nf 1//3 2//1 3//2\n"
    )
    obj = read_obj(tmp_path / "m.obj")
    assert obj.normals.tolist() == [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    assert obj.normals.dtype == np.float32


def test_obj_normals_by_index_with_texture_coordinates_and_negative_indices(tmp_path):
    (tmp_path / "m.obj").write_text(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
        "vn 0 0 1\nvn 0 1 0\n"
        "f 1/1/-1 2/2/-2 3/3/-2\n"
    )
    assert read_obj(tmp_path / "m.obj").normals.tolist() == [[0, 1, 0], [0, 0, 1], [0, 0, 1]]


def test_obj_vertex_with_two_normals_takes_their_mean_and_unnamed_vertices_none(tmp_path):
    """A hard edge: one vertex named with two normals gets their normalised mean; a vertex no
    face names a normal for leaves the normals to be estimated (None)."""
    body = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nvn 1 0 0\nvn 0 1 0\n"
    (tmp_path / "edge.obj").write_text(body + "f 1//1 2//1 3//1\nf 1//2 3//2 4//2\n")
    n = read_obj(tmp_path / "edge.obj").normals
    assert np.allclose(n[0], [2**-0.5, 2**-0.5, 0]) and np.allclose(n[3], [0, 1, 0])
    (tmp_path / "part.obj").write_text(body + "f 1//1 2//1 3//1\nf 1 3 4\n")
    assert read_obj(tmp_path / "part.obj").normals is None


def test_obj_point_cloud_pairs_normals_in_order_and_bad_normal_index_is_refused(tmp_path):
    (tmp_path / "cloud.obj").write_text("v 0 0 0\nv 1 0 0\nvn 0 0 1\nvn 0 1 0\n")
    assert read_obj(tmp_path / "cloud.obj").normals.tolist() == [[0, 0, 1], [0, 1, 0]]
    (tmp_path / "bad.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//5\n")
    with pytest.raises(InputError, match=r"bad\.obj:5: a face names normal 5, but 1 'vn'"):
        read_obj(tmp_path / "bad.obj")
