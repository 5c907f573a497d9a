"""Scan import: read existing scans (PLY ASCII/binary, OBJ vertices, XYZ text) and validate them.

Used by the capture stage when ``[capture] source = "files"``. Every problem is one line naming
the file, what is wrong and the fix: an empty file, NaN or infinite coordinates, a wrong column
count, a truncated binary, or a cloud 1000 times too large for a face (millimetres written as
metres: set ``[capture] units``). Normals, where the file has them, are turned to face the
scanner position the session gives (``[capture] scanner_position_m``).
`read_landmarks` reads the iBUG-68 landmarks a session gives for a scan.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import InputError
from visemesh.formats import Normals, Points, read_ply
from visemesh.geometry.obj import read_obj
from visemesh.geometry.views import surrounding

UNITS_M = {"m": 1.0, "cm": 0.01, "mm": 0.001}
# A face scan spans ~0.1-0.4 m; a bounding-box diagonal above this is not metres.
MAX_FACE_DIAGONAL_M = 3.0
MIN_POINTS = 100


@dataclass(frozen=True)
class ImportedScan:
    """points (n, 3) float64 metres; normals (n, 3) float32 unit, facing the scanner, or None."""

    points: Points
    normals: Normals | None
    format: str


def read_xyz(path: Path) -> tuple[Points, Normals | None]:
    """XYZ text: one point a line, ``x y z`` or ``x y z nx ny nz`` (spaces, tabs or commas);
    blank lines and lines starting with # are ignored."""
    rows, width = [], None
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.replace(",", " ").split()
        if len(fields) not in (3, 6):
            raise InputError(
                f"{path}:{lineno}: {len(fields)} columns, expected 3 (x y z) or 6 "
                f"(x y z nx ny nz); fix that line or re-export the scan"
            )
        if width is None:
            width = len(fields)
        elif len(fields) != width:
            raise InputError(
                f"{path}:{lineno}: {len(fields)} columns where earlier lines have "
                f"{width}; every line needs the same columns"
            )
        try:
            rows.append([float(f) for f in fields])
        except ValueError:
            raise InputError(
                f"{path}:{lineno}: not a number in {line[:60]!r}; XYZ lines hold numbers only"
            ) from None
    if not rows:
        raise InputError(f"{path}: no points (empty file); re-export the scan")
    table = np.array(rows, dtype=np.float64)
    normals = table[:, 3:6].astype(np.float32) if width == 6 else None
    return table[:, :3], normals


READERS = {".ply": "ply", ".obj": "obj", ".xyz": "xyz", ".txt": "xyz", ".asc": "xyz", ".pts": "xyz"}


def read_scan(path: Path, units: str = "m") -> ImportedScan:
    """Read and validate one scan file; returns points in metres.

    units : the unit of the file's coordinates, one of `UNITS_M`.
    """
    path = Path(path)
    if units not in UNITS_M:
        raise InputError(
            f"[capture] units = {units!r} is not a unit; use one of {', '.join(UNITS_M)}"
        )
    kind = READERS.get(path.suffix.lower())
    if kind is None:
        raise InputError(
            f"{path}: unknown scan format {path.suffix!r}; use PLY, OBJ or XYZ "
            f"({', '.join(sorted(READERS))})"
        )
    if not path.is_file():
        raise InputError(f"{path}: no such scan file; check [capture] scans in session.toml")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: the file is empty; re-export or re-transfer the scan")
    if kind == "ply":
        ply = read_ply(path)
        points, normals = ply.points, ply.normals
    elif kind == "obj":
        obj = read_obj(path)
        points, normals = obj.points, obj.normals
    else:
        points, normals = read_xyz(path)
    return ImportedScan(*validate(points, normals, path, units), format=kind)


def check_scanner_outside(
    points: Points, normals: Normals | None, position: np.ndarray, path: Path | str
) -> None:
    """InputError when the scanner position lies inside the scan's bounding box and the scan
    does not lie around it: a scanner sees a face from outside it, and from inside every
    normal turns inward. A scan around the position (a turntable's, or a face exported about
    its own centre with the session's position left at its default: `surrounding`) is no
    error: cleanup finds where the face is seen from. The fix names a position in front of the
    face: along the file's mean normal, or +z (the scanner frame's face looks toward +z)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    if not np.all((lo < position) & (position < hi)) or surrounding(points, position):
        return
    centre = np.median(points, axis=0)
    facing = np.array([0.0, 0.0, 1.0])
    if normals is not None and np.linalg.norm(normals.mean(axis=0)) > 0.3:
        facing = normals.mean(axis=0) / np.linalg.norm(normals.mean(axis=0))
    guess = centre + 0.6 * facing
    box = ", ".join(f"{a} {low:.3f}..{high:.3f}" for a, low, high in zip("xyz", lo, hi))
    raise InputError(
        f"{path}: the scanner position {[round(float(c), 3) for c in position]} "
        f"lies inside the scan ({box} m); set [capture] scanner_position_m to "
        f"where the scanner stood, e.g. "
        f"{[round(float(c), 2) for c in guess]} (0.6 m in front of the face)"
    )


def validate(
    points: np.ndarray, normals: np.ndarray | None, path: Path | str, units: str = "m"
) -> tuple[Points, Normals | None]:
    """Check a cloud and scale it to metres: (points (n, 3) float64, normals or None)."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{path}: points must be (n, 3), got {points.shape}")
    if len(points) == 0:
        raise InputError(f"{path}: no points (empty scan); re-export the scan")
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise InputError(
            f"{path}: {int(bad.sum())} points have NaN or infinite coordinates "
            f"(first: point {first}); remove them or re-export the scan"
        )
    if len(points) < MIN_POINTS:
        raise InputError(
            f"{path}: only {len(points)} points, at least {MIN_POINTS} expected "
            f"for a face scan; export the whole scan, not a selection"
        )
    points = points * UNITS_M[units]
    with np.errstate(over="ignore"):  # coordinates near 1e308: inf, refused below
        diagonal = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    if diagonal > MAX_FACE_DIAGONAL_M:
        hint = (
            'the coordinates look like millimetres: set [capture] units = "mm"'
            if 100 < diagonal < 3000
            else "check the scan's unit and set [capture] units (m, cm or mm)"
        )
        raise InputError(
            f"{path}: the scan spans {diagonal:.4g} m, far too large for a face (~0.3 m); {hint}"
        )
    if normals is not None:
        normals = np.asarray(normals, np.float32)
        with np.errstate(over="ignore"):  # an absurd normal's length is inf: unusable
            length = np.linalg.norm(normals, axis=1)
        if (
            normals.shape != points.shape
            or not np.isfinite(normals).all()
            or not np.isfinite(length).all()
            or (length == 0).any()
        ):
            normals = None  # unusable normals: cleanup estimates its own
        else:
            normals = normals / length[:, None]
    return points, normals


def orient_normals(points: Points, normals: Normals, scanner_m: np.ndarray) -> Normals:
    """Flip normals that face away from the scanner position (3,) metres."""
    toward = np.asarray(scanner_m, np.float64)[None, :] - points
    flip = np.einsum("ij,ij->i", normals.astype(np.float64), toward) < 0
    out = normals.copy()
    out[flip] *= -1
    return out


def scanner_position(path: Path | None) -> np.ndarray:
    """Where scanner.json says the scan is seen from (3,) metres; the origin without one."""
    return read_scanner(path)[0]


def read_scanner(path: Path | None) -> tuple[np.ndarray, dict]:
    """scanner.json: (its position_m (3,) metres, the whole record); the origin and {} without
    one."""
    if path is None:
        return np.zeros(3), {}
    try:
        record = json.loads(Path(path).read_text(encoding="utf-8"))
        pos = np.asarray(record["position_m"], np.float64).reshape(3)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(
            f'{path}: no valid position_m ({exc}); expected {{"position_m": [x, y, z], ...}}'
        ) from None
    return pos, record


def read_landmarks(path: Path | None, scale: float = 1.0) -> dict:
    """A landmarks JSON (contract: {"scheme": "ibug68", "points": {"48": [x, y, z]}}), checked
    and scaled to metres; None gives an empty set."""
    if path is None:
        return {"scheme": "ibug68", "points": {}}
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(
            f"{path}: cannot read the landmarks ({exc}); write JSON like "
            f'{{"scheme": "ibug68", "points": {{"48": [x, y, z]}}}}'
        ) from None
    if not isinstance(data, dict) or data.get("scheme") != "ibug68":
        raise InputError(
            f'{path}: landmarks scheme must be "ibug68", got '
            f"{data.get('scheme') if isinstance(data, dict) else data!r}"
        )
    points = data.get("points", {})
    out = {}
    for key in sorted(points, key=lambda k: int(k) if str(k).isdigit() else -1):
        value = points[key]
        if not (str(key).isdigit() and 0 <= int(key) < 68):
            raise InputError(f"{path}: landmark {key!r} is not an iBUG-68 index 0..67")
        if (
            not isinstance(value, list)
            or len(value) != 3
            or not all(isinstance(c, (int, float)) and np.isfinite(c) for c in value)
        ):
            raise InputError(
                f"{path}: landmark {key} must be [x, y, z] finite numbers, got {value!r}"
            )
        out[str(int(key))] = [float(c) * scale for c in value]
    return {"scheme": "ibug68", "points": out}
