"""The artefacts stages hand each other: one typed reader and writer per kind.

A stage reads what an upstream stage wrote through these, and nowhere else, so that a file's
layout is written down once and a damaged or foreign file is refused with one line that names
it and how to make it again (an `InputError`).

=============  ==================  ==================================================
kind           file                written by -> read by
=============  ==================  ==================================================
template       template.npz        template -> fit
fitted mesh    fitted.npz          fit -> uv_atlas, meshes, bake, teeth, render, export
atlas          atlas.npz           uv_atlas -> meshes, bake, teeth, texture, render, export
texture        texture.exr         bake, texture -> teeth, texture, render
teeth          teeth.exr           teeth -> texture (a texture of the upper teeth)
coverage       coverage.png        bake -> texture, bake[v] (the neutral's)
phones         phones.json         segment -> timeline
weights        weights.npy         timeline -> render, export
camera         camera.json         the session -> bake
=============  ==================  ==================================================

The camera's calibration (camera.json) is the session's: `read_camera` reads it for bake.
Arrays are in metres; the .npz files are written by `write_npz` (the same arrays give the
same bytes).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import InputError
from visemesh.formats import UV, Faces, Image, Points, write_json, write_npz
from visemesh.texture.camera import Camera, parse_camera
from visemesh.texture.images import read_exr, read_png, srgb_encode, write_exr, write_png


def _read_npz(
    path: Path, keys: tuple[str, ...], optional: tuple[str, ...], what: str, fix: str
) -> dict[str, np.ndarray]:
    """The arrays `keys` (all needed) and `optional` (where present) of an .npz."""
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in keys if k not in data.files]
            if missing:
                raise InputError(
                    f"{Path(path).name}: not a {what} (no {', '.join(missing)}); {fix}"
                )
            return {k: data[k] for k in keys + optional if k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise InputError(f"{Path(path).name}: cannot read the {what} ({exc}); {fix}") from None


def _arrays(artefact: Any) -> dict[str, np.ndarray]:
    return {
        f.name: getattr(artefact, f.name)
        for f in fields(artefact)
        if getattr(artefact, f.name) is not None
    }


@dataclass(frozen=True)
class Template:
    """The generic face every viseme is fitted with.

    vertices : (n, 3) float64, metres.   faces : (m, 3) int32.
    part : (n,) uint8, `visemesh.registration.generic_face` PART_NAMES codes (skin, teeth, ...).
    landmarks : (68,) int32 iBUG-68 vertex indices, -1 where the template lacks one.
    mouth_loop : (k,) int32, the lip opening's rim in order (empty where there is none).
    """

    vertices: Points
    faces: Faces
    part: np.ndarray
    landmarks: np.ndarray
    mouth_loop: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        """The fields as the mapping of arrays the registration functions take."""
        return _arrays(self)


def read_template(path: Path) -> Template:
    data = _read_npz(
        path,
        ("vertices", "faces", "part", "landmarks", "mouth_loop"),
        (),
        "template",
        "re-run template",
    )
    return Template(**data)


def write_template(path: Path, arrays: dict[str, np.ndarray]) -> None:
    write_npz(path, _arrays(Template(**arrays)))


@dataclass(frozen=True)
class FittedMesh:
    """One viseme's fitted mesh: the template's topology on the person's face.

    vertices : (n, 3) float32, metres.  faces (m, 3) int32, part (n,) uint8 and landmarks
    (68,) int32 (-1 where the template lacks one) as the template's.
    """

    vertices: np.ndarray
    faces: Faces
    part: np.ndarray
    landmarks: np.ndarray


def read_every_fitted(given: dict | None, visemes: tuple[str, ...], stage: str) -> list[FittedMesh]:
    """The fitted mesh of each of `visemes`, in their order, from a stage's {viseme: path}
    input; InputError naming `stage` and the visemes without one."""
    given = given or {}
    missing = [v for v in visemes if v not in given]
    if missing:
        raise InputError(f"{stage}: no fitted mesh for viseme(s) {missing}; run fit for them")
    return [read_fitted(given[v]) for v in visemes]


def read_fitted(path: Path) -> FittedMesh:
    data = _read_npz(
        path, ("vertices", "faces", "part", "landmarks"), (), "fitted mesh", "re-run fit"
    )
    vertices, faces = data["vertices"], data["faces"]
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(
            f"{Path(path).name}: needs vertices (n, 3) and faces (m, 3), got "
            f"{vertices.shape} and {faces.shape}; re-run fit"
        )
    data["vertices"] = vertices.astype(np.float32)
    return FittedMesh(**data)


def write_fitted(path: Path, mesh: FittedMesh) -> None:
    write_npz(
        path,
        _arrays(
            FittedMesh(np.asarray(mesh.vertices, np.float32), mesh.faces, mesh.part, mesh.landmarks)
        ),
    )


@dataclass(frozen=True)
class Atlas:
    """The UV layout every viseme's texture shares.

    uv : (k, 2) float32 in [0, 1], v up.  faces_uv : (m, 3) int32 into uv, one row per face.
    vertex_of_uv : (k,) int32, the mesh vertex of each UV vertex (the mesh split at seams).
    """

    uv: UV
    faces_uv: Faces
    vertex_of_uv: np.ndarray


def read_atlas(path: Path) -> Atlas:
    return Atlas(
        **_read_npz(path, ("uv", "faces_uv", "vertex_of_uv"), (), "UV atlas", "re-run uv_atlas")
    )


def write_atlas(path: Path, atlas: Atlas) -> None:
    write_npz(path, _arrays(atlas))


def read_texture(path: Path, size: int | None = None, fix: str = "re-run bake") -> Image:
    """A texture.exr in the shared atlas: (px, px, 3) float32 linear, row 0 at the top.

    size : the px it must have (the session's texture_px); None: any square. InputError names
    the file, its size and `fix`.
    """
    texture = read_exr(Path(path), fix=fix)
    if size is not None and texture.shape[:2] != (size, size):
        raise InputError(f"{Path(path).name}: {texture.shape[1]} px, expected {size}; {fix}")
    if texture.shape[0] != texture.shape[1]:
        raise InputError(
            f"{Path(path).name}: a square texture expected, got "
            f"{texture.shape[1]}x{texture.shape[0]}; {fix}"
        )
    return texture


def write_texture(path: Path, texture: Image, preview: Path | None = None) -> None:
    """texture.exr as half floats (linear), and where `preview` is given its 8-bit sRGB PNG."""
    write_exr(Path(path), texture, half=True)
    if preview is not None:
        write_png(Path(preview), np.rint(srgb_encode(texture) * 255).astype(np.uint8))


def read_coverage(path: Path | None, size: int) -> np.ndarray:
    """coverage.png: (size, size) uint8 codes (what each texel was baked from)."""
    if path is None:
        raise InputError("bake[neutral] coverage.png is missing; re-run bake for the neutral")
    codes = read_png(path, fix="re-run bake")
    if codes.shape[:2] != (size, size):
        raise InputError(f"{Path(path).name}: coverage is not {size} px; re-run bake")
    return codes[..., 0]


def read_phones(path: Path) -> list[dict[str, Any]]:
    """phones.json: contiguous ``[{"start_s", "end_s", "phone", "word"}]`` in time order."""
    try:
        phones = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(
            f"{Path(path).name}: cannot read the phones ({exc}); re-run segment"
        ) from None
    if not isinstance(phones, list) or not all(
        isinstance(p, dict) and {"start_s", "end_s", "phone"} <= p.keys() for p in phones
    ):
        raise InputError(
            f"{Path(path).name}: not a list of phones with start_s, end_s and phone; re-run segment"
        )
    return phones


def write_phones(path: Path, phones: list[dict[str, Any]]) -> None:
    write_json(path, phones)


WEIGHT_EPS = 1e-6  # weights this far below 0 are the timeline's rounding


def read_weights(path: Path, visemes: tuple[str, ...]) -> np.ndarray:
    """weights.npy: (n_frames, n_visemes) float32, columns in the order of `visemes`; finite,
    >= 0, rows summing to 1, else one line naming the file and the fix."""
    try:
        weights = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(f"{path}: cannot read the weights ({exc}); re-run timeline") from None
    if weights.ndim != 2 or weights.shape[1] != len(visemes):
        raise InputError(
            f"{path}: weights of shape {weights.shape} do not match the "
            f"{len(visemes)} fitted visemes {list(visemes)}; re-run timeline with "
            f"the session's viseme inventory"
        )
    if not np.all(np.isfinite(weights)) or np.any(weights < -WEIGHT_EPS):
        raise InputError(f"{path}: weights must be finite and non-negative; re-run timeline")
    sums = weights.sum(axis=1)
    if len(sums) and np.max(np.abs(sums - 1)) > 1e-3:
        bad = int(np.argmax(np.abs(sums - 1)))
        raise InputError(
            f"{path}: frame {bad} weights sum to {sums[bad]:.4f}, not 1; re-run timeline"
        )
    return np.asarray(weights, dtype=np.float32)


def write_weights(path: Path, weights: np.ndarray) -> None:
    np.save(path, np.asarray(weights, np.float32), allow_pickle=False)


def read_camera(path: Path | None) -> Camera:
    """The session's camera.json: intrinsics, distortion and pose in the scanner's frame."""
    if path is None:
        raise InputError(
            "session [camera] calibration is not set; name camera.json, the "
            "studio's calibration (intrinsics, distortion, pose in the scanner frame)"
        )
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(f"{Path(path).name}: cannot read ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise InputError(
            f"{Path(path).name}: not valid JSON (line {exc.lineno}: {exc.msg})"
        ) from None
    return parse_camera(data, Path(path).name)
