"""Blender check of a session's animation.glb: what a Blender user gets when importing it.

Run, after `visemesh demo`, with a Python that has bpy (Blender as a Python module; its wheel
is built for one Python, 3.11 for Blender 4.5, and weighs 370 MB, so it is not in the dev
extra):

    python3.11 -m venv .venv-blender && .venv-blender/bin/pip install bpy pillow
    .venv-blender/bin/python bench/blender.py [--workspace workspace] [--session demo]
                                              [--samples 16]

Checks and figures: the import's own report; the shape keys (Basis and one per viseme, named
as the visemes); the `speech` action's frame range against the speech's duration (within a
frame); and a Cycles render through the render stage's camera at the wide-open viseme's frame
(aa at full weight), against the render stage's frame there: PSNR over the face and over the
mouth's opening, and the opening's mean colour in both (the open mouth's teeth and cavity, not
the lips' pink).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# numpy, the standard library and the engine's errors only: a Python with bpy need not have
# visemesh's other needs (scipy, OpenImageIO, ...)
from visemesh.rendering.gltf import animation_weights  # noqa: E402
from visemesh.rendering.player import pixels_in_frame, read_player_data  # noqa: E402


def opening_mask(out: Path, viseme: str, data: dict) -> np.ndarray:
    """Inside the viseme's inner lip contour (landmarks 60-67) in the frame."""
    from PIL import Image, ImageDraw

    points = json.loads((out / "meshes" / f"{viseme}.landmarks.json").read_text())["points"]
    px = pixels_in_frame(np.array([points[str(i)] for i in range(60, 68)]), data)
    image = Image.new("L", tuple(data["size"]), 0)
    ImageDraw.Draw(image).polygon([tuple(p) for p in px], fill=1)
    return np.asarray(image, bool)


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    mse = float(((a.astype(float) - b.astype(float))[mask] ** 2).mean())
    return 10 * math.log10(255.0**2 / max(mse, 1e-12))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workspace", type=Path, default=ROOT / "workspace")
    ap.add_argument("--session", default="demo")
    ap.add_argument("--samples", type=int, default=16)
    args = ap.parse_args()
    try:
        import bpy
    except ImportError:
        print("skipped: bpy is not installed in this Python (optional; the docstring says how)")
        return 0  # `make bench` runs every bench: an optional one without its module is no failure
    from PIL import Image

    out = args.workspace / "out" / args.session
    glb = out / "animation.glb"
    data = read_player_data(out / "player_data.js")
    names, weights = animation_weights(glb.read_bytes())

    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = bpy.ops.import_scene.gltf(filepath=str(glb))
    print(f"import: {sorted(result)}")
    meshes = [o for o in bpy.data.objects if o.type == "MESH"]
    face = meshes[0]
    keys = [k.name for k in face.data.shape_keys.key_blocks]
    print(
        f"shape keys: {len(keys)} ({keys[0]} + {len(keys) - 1}), named as the visemes: "
        f"{keys[1:] == names}"
    )
    scene = bpy.context.scene
    actions = {a.name: a for a in bpy.data.actions}
    speech = next((a for n, a in actions.items() if n.startswith("speech")), None)
    if speech is None:
        print(f"no speech action among {sorted(actions)}")
        return 1
    start, end = speech.frame_range
    fps = scene.render.fps / scene.render.fps_base
    last_sample_s = (len(weights) - 1) / data["fps"]
    print(
        f"action {speech.name!r}: frames {start:.0f}-{end:.0f} at {fps:g} fps = "
        f"{(end - start) / fps:.3f} s; the glb's last sample {last_sample_s:.3f} s, the speech "
        f"{data['duration_s']:.3f} s (a frame: {1 / data['fps']:.3f} s)"
    )

    # the moment: aa at full weight, keys set directly (the action removed)
    frame = int(np.argmax(weights[:, names.index("aa")]))
    face.data.shape_keys.animation_data_clear()
    for name, w in zip(names, weights[frame]):
        face.data.shape_keys.key_blocks[name].value = float(w)
    # the mesh in the scanner's frame (the node's centring and head frame undone), as Blender
    # holds glTF's +y up: (x, y, z) -> (x, -z, y)
    for o in bpy.data.objects:
        o.parent = None
        o.matrix_world.identity()
    convert = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    view = np.asarray(data["view"]).reshape(4, 4).T  # GL eye from scanner
    projection = np.asarray(data["projection"]).reshape(4, 4).T
    width, height = data["size"]
    eye_from_scanner = view[:3, :3]  # rows: right, up, backward (GL eye axes)
    eye = -eye_from_scanner.T @ view[:3, 3]
    world = np.eye(4)
    world[:3, :3] = convert @ eye_from_scanner.T  # Blender's camera: -Z forward, +Y up
    world[:3, 3] = convert @ eye
    camera_data = bpy.data.cameras.new("render camera")
    camera_data.sensor_fit = "HORIZONTAL"
    camera_data.sensor_width = 36.0
    camera_data.lens = projection[0, 0] / 2 * camera_data.sensor_width  # fx / width * sensor
    camera_data.clip_start, camera_data.clip_end = 0.01, 10.0
    camera = bpy.data.objects.new("render camera", camera_data)
    scene.collection.objects.link(camera)
    import mathutils

    camera.matrix_world = mathutils.Matrix(world.tolist())
    scene.camera = camera
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = args.samples
    scene.cycles.use_denoising = False
    scene.cycles.filter_width = 0.01  # a pixel's own colour, as the rasteriser takes it
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"
    scene.world = bpy.data.worlds.new("black")
    scene.world.color = (0, 0, 0)
    with tempfile.TemporaryDirectory() as folder:
        scene.render.filepath = str(Path(folder) / "cycles.png")
        scene.render.image_settings.file_format = "PNG"
        scene.render.image_settings.color_mode = "RGB"
        bpy.ops.render.render(write_still=True)
        ours = np.asarray(Image.open(scene.render.filepath).convert("RGB"))
    theirs = np.asarray(Image.open(out / "frames" / f"frame_{frame:05d}.png").convert("RGB"))
    face_mask = theirs.sum(axis=2) > 0
    opening = opening_mask(out, "aa", data)
    print(
        f"Cycles at frame {frame} (aa at full weight) vs the render stage's frame: "
        f"{psnr(ours, theirs, face_mask):.1f} dB over the face, "
        f"{psnr(ours, theirs, opening):.1f} dB over the mouth's opening; the opening's mean "
        f"sRGB colour {ours[opening].mean(axis=0).round().tolist()} (Cycles) vs "
        f"{theirs[opening].mean(axis=0).round().tolist()} (render)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
