"""File formats shared by the stages and the studio: PLY meshes and clouds, sorted-key JSON, npz.

PLY is written binary little-endian with float32 coordinates; read accepts binary
little/big-endian and ASCII, vertex properties x y z [nx ny nz] [red green blue] [u v / s t] and
faces as a list property, whatever else the elements carry (a face's colour or texture
coordinates, as MeshLab and scanner software write them); polygons become triangle fans. A file
the readers cannot use is an InputError of one line naming it, the problem and the fix, never
another exception. Array aliases used across stages live here.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import InputError

Points = np.ndarray  # (n, 3) float64, metres
Normals = np.ndarray  # (n, 3) float32, unit length
Faces = np.ndarray  # (m, 3) int32, vertex indices
UV = np.ndarray  # (n, 2) float32 in [0, 1]
Image = np.ndarray  # (h, w, c) float32, linear light unless a name says otherwise

PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
INTEGER_TYPES = frozenset(k for k, v in PLY_TYPES.items() if v[0] in "iu")
FACE_LISTS = ("vertex_indices", "vertex_index")  # the face element's list of corners
REEXPORT = "re-export it as PLY (binary or ASCII)"
RETRANSFER = "re-export or re-transfer the file"


@dataclass(frozen=True)
class Ply:
    """What a PLY file holds. Absent parts are None."""

    points: Points
    normals: Normals | None = None
    colors: np.ndarray | None = None  # (n, 3) uint8
    uv: UV | None = None
    faces: Faces | None = None


def write_json(path: Path, data: Any) -> None:
    """Sorted keys, two-space indent, trailing newline: the same data gives the same bytes."""
    Path(path).write_text(
        json.dumps(data, sort_keys=True, indent=2, allow_nan=False) + "\n", encoding="utf-8"
    )


def write_ply(
    path: Path,
    points: Points,
    normals: Normals | None = None,
    colors: np.ndarray | None = None,
    uv: UV | None = None,
    faces: Faces | None = None,
) -> None:
    """Write a binary little-endian PLY: float32 x y z, optional nx ny nz, red green blue, u v."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {points.shape}")
    n = len(points)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    columns = [points[:, 0], points[:, 1], points[:, 2]]
    for names, values, dtype in (
        (("nx", "ny", "nz"), normals, "<f4"),
        (("red", "green", "blue"), colors, "u1"),
        (("u", "v"), uv, "<f4"),
    ):
        if values is None:
            continue
        values = np.asarray(values)
        if values.shape != (n, len(names)):
            raise ValueError(f"{names} must be ({n}, {len(names)}), got {values.shape}")
        fields += [(name, dtype) for name in names]
        columns += [values[:, i] for i in range(len(names))]
    vertex = np.empty(n, dtype=fields)
    for (name, _), column in zip(fields, columns):
        vertex[name] = column
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {'float' if d == '<f4' else 'uchar'} {name}" for name, d in fields]
    body = [vertex.tobytes()]
    if faces is not None:
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"faces must be (m, 3), got {faces.shape}")
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
        face = np.empty(len(faces), dtype=[("count", "u1"), ("index", "<i4", (3,))])
        face["count"] = 3
        face["index"] = faces
        body.append(face.tobytes())
    header.append("end_header")
    Path(path).write_bytes(("\n".join(header) + "\n").encode("ascii") + b"".join(body))


def read_ply(path: Path) -> Ply:
    """Read a PLY point cloud or triangle mesh.

    Any content the reader cannot use (a malformed header, an unknown type, a body shorter than
    the header says, NaN or infinite coordinates, a face naming a vertex the file lacks) is an
    InputError of one line naming the file, the problem and the fix.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror}); check the path") from None
    fmt, elements, body_start = _ply_header(path, data)
    arrays: dict[str, np.ndarray] = {}
    if fmt == "ascii":
        _read_ascii(path, data[body_start:], elements, arrays)
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        _read_binary(path, data[body_start:], elements, arrays, order)
    vertex = arrays.get("vertex")
    if vertex is None or not {"x", "y", "z"} <= set(vertex.dtype.names or ()):
        raise InputError(
            f"{path}: no vertex element with x, y, z; {REEXPORT} with the "
            f"vertex positions as properties x, y, z"
        )

    def columns(*names: str) -> np.ndarray | None:
        if all(n in vertex.dtype.names for n in names):
            return np.stack([vertex[n] for n in names], axis=1)
        return None

    with np.errstate(all="ignore"):  # a signalling NaN warns in the cast; refused below
        points = columns("x", "y", "z").astype(np.float64)
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise InputError(
            f"{path}: {int(bad.sum())} vertices have NaN or infinite coordinates "
            f"(first: vertex {int(np.flatnonzero(bad)[0])}); remove them or "
            f"re-export the file"
        )
    faces = arrays.get("face")
    if faces is not None and faces.dtype.names:  # a face element without a list
        raise InputError(f"{path}: face element has no vertex_indices list; {REEXPORT}")
    if faces is not None and len(faces) and faces.max() >= len(points):
        raise InputError(
            f"{path}: a face names vertex {int(faces.max())}, the file has "
            f"{len(points)} vertices; {REEXPORT}"
        )
    uv = columns("u", "v")
    if uv is None:
        uv = columns("s", "t")
    colors = columns("red", "green", "blue")
    normals = columns("nx", "ny", "nz")
    with np.errstate(all="ignore"):  # NaN normals are dropped by their readers
        return Ply(
            points=points,
            normals=None if normals is None else normals.astype(np.float32),
            colors=None if colors is None else colors.astype(np.uint8),
            uv=None if uv is None else uv.astype(np.float32),
            faces=faces,
        )


def _ply_header(path: Path, data: bytes) -> tuple[str, list, int]:
    """A PLY header, checked: (format, [(element, count, [property words])], body offset).

    Property words are ``[type, name]`` or ``["list", count type, item type, name]``.
    """
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise InputError(f"{path}: not a PLY file (no 'ply' magic or no end_header); {REEXPORT}")
    newline = data.find(b"\n", end)
    body_start = len(data) if newline < 0 else newline + 1
    fmt, elements = None, []

    def bad(number: int, problem: str) -> InputError:
        return InputError(f"{path}: header line {number}: {problem}; {REEXPORT}")

    for number, line in enumerate(data[:end].decode("ascii", "replace").splitlines()[1:], 2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue  # free text, in any encoding
        if "\ufffd" in line or not all(c.isprintable() or c.isspace() for c in line):
            raise bad(
                number, "not text (binary or non-ASCII bytes); the file is damaged or not a PLY"
            )
        if words[0] == "format":
            if len(words) < 2 or words[1] not in PLY_FORMATS:
                raise bad(
                    number,
                    f"unsupported PLY format {' '.join(words[1:2])!r}, expected "
                    f"one of {', '.join(PLY_FORMATS)}",
                )
            if fmt is not None:
                raise bad(number, "a second format line")
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdecimal():
                raise bad(
                    number,
                    f"{line.strip()!r} is not 'element <name> <count>' with a whole number count",
                )
            if any(e[0] == words[1] for e in elements):
                raise bad(number, f"a second element {words[1]!r}")
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise bad(number, "a property before any element")
            element, props = elements[-1][0], elements[-1][2]
            if len(words) == 3 and words[1] != "list":
                types = words[1:2]
            elif len(words) == 5 and words[1] == "list":
                types = words[2:4]
            else:
                raise bad(
                    number,
                    f"{line.strip()!r} is not 'property <type> <name>' or "
                    f"'property list <count type> <item type> <name>'",
                )
            unknown = [t for t in types if t not in PLY_TYPES]
            if unknown:
                raise bad(
                    number,
                    f"unknown property type {unknown[0]!r}; PLY types are char, "
                    f"uchar, short, ushort, int, uint, float, double (or int8 "
                    f"... float64)",
                )
            if words[1] == "list" and (
                words[2] not in INTEGER_TYPES
                or (element == "face" and words[4] in FACE_LISTS and words[3] not in INTEGER_TYPES)
            ):
                raise bad(
                    number,
                    f"list {words[4]!r} has {words[2]} counts and {words[3]} "
                    f"items; counts (and a face's vertex indices) are integers",
                )
            if any(p[-1] == words[-1] for p in props):
                raise bad(number, f"a second property {words[-1]!r} in element {element!r}")
            props.append(words[1:])
        elif words[0] != "end_header":
            raise bad(
                number,
                f"unknown keyword {words[0]!r}; a PLY header has format, "
                f"element, property and comment lines",
            )
    if fmt is None:
        raise InputError(f"{path}: no format line in the PLY header; {REEXPORT}")
    for name, count, props in elements:
        if count and not props:
            raise InputError(
                f"{path}: element {name!r} has {count} rows but no properties; {REEXPORT}"
            )
    return fmt, elements, body_start


def _fan(polygons: list[np.ndarray] | np.ndarray) -> np.ndarray:
    """(m, 3) int32 triangles of polygons (each a sequence of vertex indices), as fans from
    each polygon's first corner; polygons with fewer than 3 corners are dropped."""
    if isinstance(polygons, np.ndarray) and polygons.ndim == 2:
        k = polygons.shape[1]
        if k < 3:
            return np.zeros((0, 3), np.int32)
        tris = [polygons[:, [0, i, i + 1]] for i in range(1, k - 1)]
        return np.stack(tris, axis=1).reshape(-1, 3).astype(np.int32)
    out = [[poly[0], poly[i], poly[i + 1]] for poly in polygons for i in range(1, len(poly) - 1)]
    return np.asarray(out, np.int32).reshape(-1, 3)


def _face_array(path: Path, name: str, lists: dict) -> np.ndarray | None:
    """The face element's corners as triangles; None for another element's lists."""
    if name != "face":
        return None
    key = next((k for k in FACE_LISTS if k in lists), None)
    if key is None:
        raise InputError(f"{path}: face element has no vertex_indices list; {REEXPORT}")
    polygons = lists[key]
    # Checked here, before int32: an index past 2**31 would wrap onto a valid vertex.
    flat = (
        polygons
        if isinstance(polygons, np.ndarray)
        else np.concatenate(polygons)
        if polygons
        else np.zeros(0, np.int64)
    )
    if flat.size and (flat.min() < 0 or flat.max() > np.iinfo(np.int32).max):
        index = int(flat.min() if flat.min() < 0 else flat.max())
        raise InputError(f"{path}: a face names vertex {index}, which cannot be; {REEXPORT}")
    return _fan(polygons)


def _read_binary(path: Path, body: bytes, elements: list, arrays: dict, order: str) -> None:
    offset = 0
    for name, count, props in elements:
        if any(p[0] == "list" for p in props):
            lists, offset = _binary_lists(path, body, offset, name, count, props, order)
            faces = _face_array(path, name, lists)
            if faces is not None:
                arrays[name] = faces
            continue
        if not props:
            continue
        dtype = np.dtype([(p[1], order + PLY_TYPES[p[0]]) for p in props])
        need = count * dtype.itemsize
        if len(body) - offset < need:
            raise InputError(
                f"{path}: truncated: {name} needs {need} bytes, the file has "
                f"{len(body) - offset}; {RETRANSFER}"
            )
        arrays[name] = np.frombuffer(body, dtype, count, offset).copy()
        offset += need


def _binary_lists(
    path: Path, body: bytes, offset: int, name: str, count: int, props: list, order: str
) -> tuple[dict, int]:
    """An element with list properties (a face's corners, and maybe its colour or texture
    coordinates beside them). Returns ({list property: (count, k) array or list of arrays},
    the offset past the element).

    Read in one go where every record's lists are as long as the first's (a triangle mesh);
    otherwise record by record (polygons of mixed sizes)."""

    def truncated() -> InputError:
        return InputError(
            f"{path}: truncated: the {name} element runs past the end of the file; {RETRANSFER}"
        )

    def length(dt: np.dtype, at: int) -> int:
        n = int(np.frombuffer(body, dt, 1, at)[0])
        if n < 0:
            raise InputError(f"{path}: a {name} list has length {n}; {REEXPORT}")
        return n

    types = [
        (p, np.dtype(order + PLY_TYPES[p[1]]), np.dtype(order + PLY_TYPES[p[2]]))
        if p[0] == "list"
        else (p, np.dtype(order + PLY_TYPES[p[0]]), None)
        for p in props
    ]
    list_names = [p[3] for p, _, item in types if item is not None]
    if count == 0:
        return {k: np.zeros((0, 0), np.int64) for k in list_names}, offset
    fields, pos = [], offset
    for p, dt, item in types:
        if item is None:
            fields.append((p[1], dt))
            pos += dt.itemsize
            continue
        if pos + dt.itemsize > len(body):
            raise truncated()
        n = length(dt, pos)
        pos += dt.itemsize + n * item.itemsize
        if pos > len(body):
            raise truncated()
        fields += [(p[3] + " count", dt), (p[3], item, (n,))]
    record = np.dtype(fields)
    if len(body) - offset >= count * record.itemsize:
        table = np.frombuffer(body, record, count, offset)
        if all(np.all(table[k + " count"] == table[k + " count"][0]) for k in list_names):
            return (
                {k: _list_values(np.asarray(table[k])) for k in list_names},
                offset + count * record.itemsize,
            )
    lists: dict = {k: [] for k in list_names}
    pos = offset
    for _ in range(count):
        for p, dt, item in types:
            if pos + dt.itemsize > len(body):
                raise truncated()
            if item is None:
                pos += dt.itemsize
                continue
            n = length(dt, pos)
            pos += dt.itemsize
            if pos + n * item.itemsize > len(body):
                raise truncated()
            lists[p[3]].append(_list_values(np.frombuffer(body, item, n, pos)))
            pos += n * item.itemsize
    return lists, pos


def _list_values(values: np.ndarray) -> np.ndarray:
    """A list property's values: int64 for integers (a face's corners), float64 otherwise (a
    face's texture coordinates, read past and dropped)."""
    return values.astype(np.int64 if values.dtype.kind in "iu" else np.float64)


def _read_ascii(path: Path, body: bytes, elements: list, arrays: dict) -> None:
    rows = body.decode("ascii", "replace").splitlines()
    line = 0
    for name, count, props in elements:
        chunk = rows[line : line + count]
        if len(chunk) < count:
            raise InputError(
                f"{path}: truncated: {name} has {count} rows declared, "
                f"{len(chunk)} present; {RETRANSFER}"
            )
        if any(p[0] == "list" for p in props):
            faces = _face_array(path, name, _ascii_lists(path, name, chunk, props))
            if faces is not None:
                arrays[name] = faces
        elif props:
            arrays[name] = _ascii_table(path, name, chunk, props)
        line += count


def _ascii_table(path: Path, name: str, rows: list[str], props: list) -> np.ndarray:
    """The rows of an ASCII element without lists, as a structured array of its properties."""
    words = [r.split() for r in rows]
    for number, w in enumerate(words, 1):
        if len(w) != len(props):
            raise InputError(
                f"{path}: {name} row {number} has {len(w)} values, the header "
                f"declares {len(props)} properties; {REEXPORT}"
            )
    try:
        table = np.array(words, dtype=np.float64).reshape(len(rows), len(props))
    except ValueError:
        number = next((i for i, w in enumerate(words, 1) if not _numbers(w)), 1)
        raise InputError(
            f"{path}: {name} row {number}: not a number in "
            f"{rows[number - 1].strip()[:60]!r}; {REEXPORT}"
        ) from None
    dtype = np.dtype([(p[1], PLY_TYPES[p[0]]) for p in props])
    out = np.empty(len(rows), dtype)
    for i, p in enumerate(props):
        column = table[:, i]
        if p[0] in INTEGER_TYPES:
            info = np.iinfo(dtype[p[1]])
            fits = np.isfinite(column) & (column >= info.min) & (column <= info.max)
            if not np.all(fits & (column == np.round(column))):
                number = int(np.flatnonzero(~fits | (column != np.round(column)))[0]) + 1
                raise InputError(
                    f"{path}: {name} row {number}: {p[1]} = "
                    f"{column[number - 1]:g} is not a {p[0]}; {REEXPORT}"
                )
        with np.errstate(over="ignore"):  # beyond float32: inf, refused as a coordinate
            out[p[1]] = column
    return out


def _numbers(words: list[str]) -> bool:
    try:
        [float(w) for w in words]
    except ValueError:
        return False
    return True


def _ascii_lists(path: Path, name: str, rows: list[str], props: list) -> dict:
    """The list properties of an ASCII element's rows: {name: [array per row]}."""
    lists: dict = {p[3]: [] for p in props if p[0] == "list"}
    for number, row in enumerate(rows, 1):
        words, at = row.split(), 0
        try:
            for p in props:
                if p[0] != "list":
                    at += 1
                    continue
                n = int(words[at])
                item = np.int64 if p[2] in INTEGER_TYPES else np.float64
                lists[p[3]].append(np.array(words[at + 1 : at + 1 + n], item))
                if len(lists[p[3]][-1]) != n:
                    raise ValueError
                at += 1 + n
        except (ValueError, IndexError, OverflowError):
            raise InputError(
                f"{path}: {name} row {number} does not match the header's "
                f"properties; re-export the file"
            ) from None
    return lists


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """An .npz that np.load reads, with the same bytes for the same arrays: np.savez stamps the
    current time into its zip entries, which would defeat the cache's early cutoff."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())
