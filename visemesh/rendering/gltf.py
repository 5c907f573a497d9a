"""glTF 2.0 binaries (GLB) of the talking face: morph targets, one per viseme, and the weights
animation (Khronos glTF 2.0 specification, section 3.7.2.2).

The base mesh is the neutral viseme; target v holds fitted_v - neutral per vertex, so with
weights that sum to 1 a viewer's neutral + sum_v w_v * target_v equals render's linear blend.
glTF vertices are the atlas's UV vertices (a seam splits a mesh vertex); texture coordinates
are flipped to glTF's top-left origin. The GLB writer is our own (JSON chunk + one binary
buffer), so the bytes depend only on the inputs.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline import InputError
from visemesh.formats import UV, Faces, Points
from visemesh.geometry.mesh import vertex_normals as unit_vertex_normals
from visemesh.params_check import check_params

FLOAT, UINT16, UINT32 = 5126, 5123, 5125  # glTF componentType
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963  # glTF bufferView target


@dataclass(frozen=True)
class Params:
    unlit: bool = True  # KHR_materials_unlit: show the texture as photographed
    centre: bool = True  # move the face's centre to the origin

    def __post_init__(self) -> None:
        check_params(self)


def vertex_normals(vertices: Points, faces: Faces) -> np.ndarray:
    """Area-weighted unit vertex normals, (n, 3) float32; (0, 0, 1) where a vertex has no face
    (glTF wants unit normals everywhere)."""
    n = unit_vertex_normals(np.asarray(vertices, dtype=np.float64), np.asarray(faces))
    faceless = ~np.any(n, axis=1)
    n[faceless] = (0.0, 0.0, 1.0)
    return n.astype(np.float32)


def build_gltf(
    vertices: np.ndarray,
    neutral_index: int,
    uv: UV,
    faces_uv: Faces,
    vertex_of_uv: np.ndarray,
    weights: np.ndarray,
    fps: float,
    visemes: tuple[str, ...],
    texture_png: bytes | None,
    params: Params = Params(),
    axes: np.ndarray | None = None,
    viseme_pngs: list[bytes] | None = None,
) -> tuple[dict[str, Any], bytes]:
    """The glTF JSON and its binary buffer.

    vertices : (n_visemes, n, 3) float32 metres.  uv : (k, 2) in [0, 1], v up.
    faces_uv : (m, 3) indices into uv.  vertex_of_uv : (k,) mesh vertex of each uv vertex.
    weights : (n_frames, n_visemes).  texture_png : the neutral texture's PNG bytes, or None.
    axes : (3, 3) the head's right, up, forward (`head_frame`) for a scan whose frame is
    not the convention's: the root node turns the head to glTF's +y up, facing +z.
    viseme_pngs : each viseme's own texture (PNG bytes, in `visemes`' order), or None: images
    1..n, named after the visemes, listed in the material's `extras.visemeTextures` (texture
    indices, in the morph targets' order) for a viewer that blends textures too.
    """
    vertices = np.asarray(vertices, dtype=np.float32)
    vou = np.asarray(vertex_of_uv, dtype=np.int64)
    base = vertices[neutral_index][vou]
    centre = (base.min(0) + base.max(0)) / 2 if params.centre else np.zeros(3, np.float32)
    blob = bytearray()
    views: list[dict[str, Any]] = []
    accessors: list[dict[str, Any]] = []

    def view(data: bytes, target: int | None = None) -> int:
        while len(blob) % 4:
            blob.append(0)
        entry = {"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)}
        if target is not None:
            entry["target"] = target
        blob.extend(data)
        views.append(entry)
        return len(views) - 1

    def accessor(
        array: np.ndarray, kind: str, component: int, target: int | None, bounds: bool = False
    ) -> int:
        entry: dict[str, Any] = {
            "bufferView": view(array.tobytes(), target),
            "componentType": component,
            "count": int(len(array)),
            "type": kind,
        }
        if bounds:
            flat = array.reshape(len(array), -1)
            entry["min"] = [float(x) for x in flat.min(0)]
            entry["max"] = [float(x) for x in flat.max(0)]
        accessors.append(entry)
        return len(accessors) - 1

    tri = np.asarray(faces_uv)
    index_type = (np.uint16, UINT16) if len(uv) < 65535 else (np.uint32, UINT32)
    indices = accessor(
        np.ascontiguousarray(tri.astype(index_type[0]).ravel()),
        "SCALAR",
        index_type[1],
        ELEMENT_ARRAY_BUFFER,
    )
    position = accessor(np.ascontiguousarray(base, dtype="<f4"), "VEC3", FLOAT, ARRAY_BUFFER, True)
    normal = accessor(vertex_normals(base, tri), "VEC3", FLOAT, ARRAY_BUFFER)
    texcoord = np.column_stack([uv[:, 0], 1.0 - uv[:, 1]]).astype("<f4")  # glTF: origin top-left
    texcoord_acc = accessor(np.ascontiguousarray(texcoord), "VEC2", FLOAT, ARRAY_BUFFER)
    targets = []
    for i in range(len(visemes)):
        delta = np.ascontiguousarray(vertices[i][vou] - base, dtype="<f4")
        targets.append({"POSITION": accessor(delta, "VEC3", FLOAT, ARRAY_BUFFER, True)})

    primitive: dict[str, Any] = {
        "attributes": {"POSITION": position, "NORMAL": normal, "TEXCOORD_0": texcoord_acc},
        "indices": indices,
        "mode": 4,
        "targets": targets,
        "material": 0,
    }
    material: dict[str, Any] = {
        "name": "face",
        "doubleSided": True,
        "pbrMetallicRoughness": {"metallicFactor": 0.0, "roughnessFactor": 1.0},
    }
    gltf: dict[str, Any] = {"asset": {"version": "2.0", "generator": "visemesh export"}}
    extensions = []
    if params.unlit:
        material["extensions"] = {"KHR_materials_unlit": {}}
        extensions.append("KHR_materials_unlit")
    if texture_png is not None:
        image_view = view(texture_png)
        gltf["images"] = [{"bufferView": image_view, "mimeType": "image/png", "name": "neutral"}]
        gltf["samplers"] = [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}]
        gltf["textures"] = [{"source": 0, "sampler": 0}]
        material["pbrMetallicRoughness"]["baseColorTexture"] = {"index": 0}
        for name, data in zip(visemes, viseme_pngs or ()):
            gltf["images"].append({"bufferView": view(data), "mimeType": "image/png", "name": name})
            gltf["textures"].append({"source": len(gltf["images"]) - 1, "sampler": 0})
        if viseme_pngs:
            material["extras"] = {"visemeTextures": list(range(1, len(gltf["textures"])))}
    mesh = {
        "name": "face",
        "primitives": [primitive],
        "weights": [0.0] * len(visemes),
        "extras": {"targetNames": list(visemes)},
    }
    node: dict[str, Any] = {"name": "face", "mesh": 0}
    if axes is not None:
        from scipy.spatial.transform import Rotation

        turn = np.asarray(axes, np.float64)
        node["rotation"] = [round(float(q), 9) for q in Rotation.from_matrix(turn).as_quat()]
        node["translation"] = [float(c) for c in -turn @ centre]
    elif np.any(centre != 0):
        node["translation"] = [float(-c) for c in centre]
    gltf.update(scene=0, scenes=[{"nodes": [0]}], nodes=[node], meshes=[mesh], materials=[material])
    w = np.asarray(weights, dtype="<f4")
    if len(w):
        times = (np.arange(len(w)) / float(fps)).astype("<f4")
        t_acc = accessor(times, "SCALAR", FLOAT, None, True)
        w_acc = accessor(np.ascontiguousarray(w.ravel()), "SCALAR", FLOAT, None)
        gltf["animations"] = [
            {
                "name": "speech",
                "samplers": [{"input": t_acc, "output": w_acc, "interpolation": "LINEAR"}],
                "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
            }
        ]
    if extensions:
        gltf["extensionsUsed"] = extensions
    while len(blob) % 4:
        blob.append(0)
    gltf["accessors"] = accessors
    gltf["bufferViews"] = views
    gltf["buffers"] = [{"byteLength": len(blob)}]
    return gltf, bytes(blob)


def glb_bytes(gltf: dict[str, Any], blob: bytes) -> bytes:
    """A GLB container: 12-byte header, JSON chunk (space padded), BIN chunk (zero padded)."""
    text = json.dumps(gltf, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 4)
    blob = blob + b"\0" * (-len(blob) % 4)
    total = 12 + 8 + len(text) + 8 + len(blob)
    return (
        struct.pack("<4sII", b"glTF", 2, total)
        + struct.pack("<I4s", len(text), b"JSON")
        + text
        + struct.pack("<I4s", len(blob), b"BIN\0")
        + blob
    )


def read_glb(data: bytes) -> tuple[dict[str, Any], bytes]:
    """Split GLB bytes back into (JSON, binary buffer); for tests and tools."""
    magic, version, total = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF" or version != 2 or total != len(data):
        raise InputError("not a glTF 2.0 binary (bad header)")
    n, kind = struct.unpack_from("<I4s", data, 12)
    gltf = json.loads(data[20 : 20 + n])
    m, _ = struct.unpack_from("<I4s", data, 20 + n)
    return gltf, data[28 + n : 28 + n + m]


def animation_weights(data: bytes) -> tuple[list[str], np.ndarray]:
    """(the morph targets' names, the `speech` animation's weights (n_frames, n_targets)
    float32) of GLB bytes `build_gltf` wrote; for tests and tools."""
    gltf, blob = read_glb(data)
    names = gltf["meshes"][0]["extras"]["targetNames"]
    acc = gltf["accessors"][gltf["animations"][0]["samplers"][0]["output"]]
    view = gltf["bufferViews"][acc["bufferView"]]
    start = view.get("byteOffset", 0)
    raw = blob[start : start + view["byteLength"]]
    return names, np.frombuffer(raw, "<f4").reshape(-1, len(names))
