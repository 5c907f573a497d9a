"""render: blending, camera, the GL rasteriser and the stage (synthetic data of the contracts' shapes)."""
from __future__ import annotations

import importlib

import json
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline import DeviceError, InputError, StageContext
from visemesh.rendering import gl
render = importlib.import_module("stages.render")
from tests import synthetic_face as sf

VISEMES = ("sil", "PP", "aa")


def uniform_textures(colours, px=16):
    return np.asarray([np.broadcast_to(np.asarray(c, np.float32), (px, px, 3)) for c in colours])


def scene_for(data, size=(64, 64), **params):
    p = render.Params(**params)
    cam = render.framing_camera(data["vertices"].reshape(-1, 3).astype(np.float64), None, size,
                                p.fov_y_deg, p.margin)
    tex = render.prepare_textures(list(data["textures"]), p.texture_format)
    return render.make_scene(data["vertices"], data["uv"], data["faces_uv"], data["vertex_of_uv"],
                             tex, cam, size, p)


def decode_png(data: bytes, tmp_path: Path) -> np.ndarray:
    import OpenImageIO as oiio
    path = tmp_path / "frame.png"
    path.write_bytes(data)
    buf = oiio.ImageBuf(str(path))
    return buf.get_pixels(oiio.UINT8)


# -- pure functions -----------------------------------------------------------------------------

def test_srgb_transfer_reference_and_round_trip():
    assert render.srgb_encode(np.array([0.0, 1.0]))[1] == pytest.approx(1.0)
    assert render.srgb_encode(np.array([0.18]))[0] == pytest.approx(0.4614, abs=1e-4)
    x = np.linspace(0, 1, 101)
    np.testing.assert_allclose(render.srgb_decode(render.srgb_encode(x)), x, atol=1e-12)


def test_active_visemes_drops_zeros_renormalises_and_caps():
    idx, w = render.active_visemes(np.array([0.0, 0.25, 0.0, 0.75]))
    assert idx.tolist() == [1, 3] and w.dtype == np.float32
    np.testing.assert_allclose(w, [0.25, 0.75])
    idx, w = render.active_visemes(np.full(20, 0.05), max_active=4)
    assert idx.tolist() == [0, 1, 2, 3]
    assert w.sum() == pytest.approx(1.0)
    with pytest.raises(InputError, match="no positive weight"):
        render.active_visemes(np.zeros(3))


def test_blend_vertices_and_textures_reference():
    v = np.stack([np.zeros((4, 3)), np.ones((4, 3))]).astype(np.float32)
    out = render.blend_vertices(v, np.array([0, 1]), np.array([0.25, 0.75], np.float32))
    assert out.shape == (4, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out, 0.75)
    tex = uniform_textures([(0, 0, 0), (1, 1, 1)], px=2)
    lin = render.blend_textures(tex, np.array([0, 1]), np.array([0.5, 0.5]))
    enc = render.blend_textures(tex, np.array([0, 1]), np.array([0.5, 0.5]), "encoded")
    np.testing.assert_allclose(lin, 0.5, atol=1e-6)
    np.testing.assert_allclose(enc, render.srgb_decode(0.5), atol=1e-6)   # darker: ~0.214
    with pytest.raises(InputError, match="blend_space"):
        render.blend_textures(tex, np.array([0]), np.array([1.0]), "rgb")


def test_camera_mvp_matches_the_opencv_projection():
    cam = {"width": 640, "height": 480, "fx": 500.0, "fy": 510.0, "cx": 320.5, "cy": 239.0,
           "rotation": np.eye(3).tolist(), "translation": [0.01, -0.02, 0.0]}
    X = np.array([0.03, 0.05, 0.6])           # in front of an OpenCV camera (z forward)
    xc = X + cam["translation"]
    u, v = cam["fx"] * xc[0] / xc[2] + cam["cx"], cam["fy"] * xc[1] / xc[2] + cam["cy"]
    clip = render.camera_mvp(cam, 0.1, 2.0) @ np.append(X, 1.0)
    ndc = clip[:3] / clip[3]
    col = (ndc[0] + 1) / 2 * cam["width"] - 0.5           # pixel centre convention
    row = cam["height"] - (ndc[1] + 1) / 2 * cam["height"] - 0.5
    assert col == pytest.approx(u) and row == pytest.approx(v)
    assert -1 < ndc[2] < 1


def test_framing_camera_centres_the_skin():
    data = sf.face(n_visemes=1, grid=8)
    cam = render.framing_camera(data["vertices"][0].astype(np.float64), data["part"], (100, 50), 20.0, 1.2)
    assert cam["width"] == 100 and cam["height"] == 50
    centre = data["vertices"][0][data["part"] == 0].mean(0)
    xc = np.asarray(cam["rotation"]) @ centre + cam["translation"]
    assert xc[2] > 0                            # in front of the camera
    assert cam["fx"] * xc[0] / xc[2] + cam["cx"] == pytest.approx(49.5, abs=2)


def test_a_head_in_a_depth_cameras_frame_is_filmed_from_in_front_upright():
    """+y down and the face toward -z (a depth camera's frame): the camera on the scanner
    convention's +z side saw the back of the head upside down. It now films the head in its
    own frame: the same picture as the head in the convention's frame."""
    from stages.bake import parse_camera, project
    from visemesh.registration.generic_face import generic_face
    from stages.meshes import head_frame
    t = generic_face()
    v, lm, part = t["vertices"].astype(np.float64), t["landmarks"], t["part"]
    assert head_frame(v, lm) is None                        # the convention: as it always was
    flip = np.diag([1.0, -1.0, -1.0])
    turned = v @ flip.T
    axes = head_frame(turned, lm)
    assert axes is not None and axes[1] @ [0, -1, 0] > 0.9 and axes[2] @ [0, 0, -1] > 0.9
    pixels = []
    for verts, frame in ((turned, axes), (v, axes @ flip)):
        cam = parse_camera(render.framing_camera(verts, part, (200, 200), 20.0, 1.2, frame))
        uv, depth = project(verts[lm[[8, 30, 36, 45]]], cam)
        assert (depth > 0).all()
        pixels.append(uv)
    np.testing.assert_allclose(pixels[0], pixels[1], atol=1e-6)
    chin, nose, right_eye, left_eye = pixels[0]
    assert right_eye[1] < chin[1] and right_eye[0] < nose[0] < left_eye[0]   # upright, facing


def test_check_weights_names_the_mismatch():
    with pytest.raises(InputError, match=r"do not match the 3 fitted visemes \['sil', 'PP', 'aa'\]"):
        render.check_weights(np.full((4, 2), 0.5), VISEMES, "weights.npy")
    with pytest.raises(InputError, match="frame 1 weights sum to 0.5000"):
        render.check_weights(np.array([[1, 0, 0], [0.5, 0, 0]], float), VISEMES, "weights.npy")


def test_gl_failure_is_one_line_naming_the_package(monkeypatch):
    import moderngl

    def fail(**kwargs):
        raise Exception("libEGL.so.1: cannot open shared object file: No such file or directory")

    monkeypatch.setattr(moderngl, "create_context", fail)
    with pytest.raises(DeviceError) as err:
        gl.create_context()
    assert "libegl1" in str(err.value) and "\n" not in str(err.value)
    assert "libgl1-mesa-dri" in gl.describe_failure("MESA-LOADER: failed to open swrast driver")


# -- the rasteriser --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def face3():
    data = sf.face(n_visemes=3, grid=12, texture_px=16)
    data["textures"] = uniform_textures([(0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (0.2, 0.5, 0.05)])
    return data


def test_weight_one_frame_shows_that_textures_colour(face3):
    scene = scene_for(face3, samples=0)
    frames = render.render_chunk({"scene": scene, "weights": np.eye(3, dtype=np.float32)})
    assert len(frames) == 3 and frames[0].shape == (64, 64, 3) and frames[0].dtype == np.uint8
    centre = [f[32, 32].astype(int) for f in frames]
    assert centre[0].tolist() == [0, 0, 0] and centre[1].tolist() == [255, 255, 255]
    expect = np.round(render.srgb_encode(np.array([0.2, 0.5, 0.05])) * 255)
    assert np.abs(centre[2] - expect).max() <= 1
    assert frames[1][0, 0].tolist() == [0, 0, 0]             # background in the corner


def test_blend_is_in_linear_light_unless_encoded(face3):
    half = np.array([[0.5, 0.5, 0.0]], np.float32)
    linear = render.render_chunk({"scene": scene_for(face3, samples=0), "weights": half})[0]
    encoded = render.render_chunk({"scene": scene_for(face3, samples=0, blend_space="encoded"),
                                   "weights": half})[0]
    assert abs(int(linear[32, 32, 0]) - round(255 * float(render.srgb_encode(0.5)))) <= 1   # 188
    assert abs(int(encoded[32, 32, 0]) - 128) <= 1


def test_texture_row_zero_is_the_top_of_the_face():
    data = sf.face(n_visemes=1, grid=12, texture_px=16)
    tex = np.zeros((16, 16, 3), np.float32)
    tex[:8, :, 0] = 1.0                    # top rows (v near 1) red
    tex[8:, :, 1] = 1.0                    # bottom rows green
    data["textures"] = tex[None]
    frame = render.render_chunk({"scene": scene_for(data, samples=0), "weights": np.ones((1, 1))})[0]
    assert frame[16, 32].tolist() == [255, 0, 0]   # upper part of the image
    assert frame[48, 32].tolist() == [0, 255, 0]


def test_multisampling_smooths_edges_and_is_deterministic(face3):
    w = np.array([[0.0, 1.0, 0.0]], np.float32)
    hard = render.render_chunk({"scene": scene_for(face3, samples=0), "weights": w})[0]
    soft = render.render_chunk({"scene": scene_for(face3, samples=4), "weights": w})[0]
    levels = lambda f: len(np.unique(f[..., 0]))
    assert levels(hard) == 2 and levels(soft) > 2
    again = render.render_chunk({"scene": scene_for(face3, samples=4), "weights": w})[0]
    assert np.array_equal(soft, again)


# -- the stage ---------------------------------------------------------------------------------

def run_stage(tmp_path: Path, inputs: dict, out: str, **params) -> Path:
    ctx = StageContext.for_test(render.STAGE, tmp_path / out, inputs=inputs,
                                settings={"render.fps": 30, "render.size": (48, 40)},
                                items={"visemes": VISEMES})
    render.run(ctx, render.Params(**params))
    return tmp_path / out


def test_stage_writes_png_frames_independent_of_chunking(tmp_path, monkeypatch):
    data = sf.face(n_visemes=3, grid=10, texture_px=16)
    inputs = sf.write_inputs(data, tmp_path / "in", VISEMES, sf.sine_weights(7, 3))
    a = run_stage(tmp_path, inputs, "a")
    monkeypatch.setattr(render, "CHUNK_FRAMES", 3)
    b = run_stage(tmp_path, inputs, "b")
    names = sorted(p.name for p in (a / "frames").iterdir())
    assert names == [f"frame_{i:05d}.png" for i in range(7)]
    for name in names:
        assert (a / "frames" / name).read_bytes() == (b / "frames" / name).read_bytes()
    img = decode_png((a / "frames" / names[0]).read_bytes(), tmp_path)
    assert img.shape == (40, 48, 3)
    report = json.loads((a / "render.json").read_text())
    assert report["frames"] == 7 and report["size"] == [48, 40] and report["visemes"] == list(VISEMES)
    assert (a / "render.json").read_bytes() == (b / "render.json").read_bytes()


def test_stage_rejects_mismatched_weights_and_missing_texture(tmp_path):
    data = sf.face(n_visemes=3, grid=6, texture_px=8)
    inputs = sf.write_inputs(data, tmp_path / "in", VISEMES, np.full((2, 2), 0.5, np.float32))
    with pytest.raises(InputError, match="do not match the 3 fitted visemes"):
        run_stage(tmp_path, inputs, "bad_weights")
    inputs = sf.write_inputs(data, tmp_path / "in2", VISEMES, sf.sine_weights(2, 3))
    del inputs["textures"]["PP"]
    with pytest.raises(InputError, match=r"no texture for viseme\(s\) \['PP'\]"):
        run_stage(tmp_path, inputs, "no_texture")


def test_stage_exr_frames_are_linear(tmp_path):
    import OpenImageIO as oiio
    data = sf.face(n_visemes=3, grid=6, texture_px=8)
    data["textures"] = uniform_textures([(0.2, 0.2, 0.2)] * 3, px=8)
    inputs = sf.write_inputs(data, tmp_path / "in", VISEMES, sf.sine_weights(1, 3))
    out = run_stage(tmp_path, inputs, "exr", frame_format="exr", texture_format="float16", samples=0)
    buf = oiio.ImageBuf(str(out / "frames" / "frame_00000.exr"))
    px = buf.get_pixels(oiio.FLOAT)
    assert px.shape == (40, 48, 3)
    assert px[20, 24, 0] == pytest.approx(0.2, abs=2e-3)


# -- speed paths keep the bytes -------------------------------------------------------------------

@pytest.mark.parametrize("samples", [0, 4])
def test_pipelined_frames_equal_one_at_a_time_rendering(face3, samples):
    """iter_frames reads frame i - 1 while frame i renders; the pixels must not change."""
    w = np.array([[1, 0, 0], [0.3, 0.7, 0], [0, 0.2, 0.8], [0, 0, 1], [0.5, 0.25, 0.25]], np.float32)
    scene = scene_for(face3, samples=samples)
    piped = render.render_chunk({"scene": scene, "weights": w})
    gpu = gl.cached(scene["key"], None)          # the Scene iter_frames built
    for row, frame in zip(w, piped):
        idx, ww = render.active_visemes(row)
        alone = gpu.render(render.blend_vertices(scene["vertices"], idx, ww), scene["mvp"], idx, ww)
        assert np.array_equal(alone, frame)
    assert not np.array_equal(piped[0], piped[1])     # the frames really differ


def test_png_frames_are_lossless_srgb8_and_thread_independent(face3, tmp_path, monkeypatch):
    w = sf.sine_weights(6, 3)
    scene = scene_for(face3, samples=4)
    frames = render.render_chunk({"scene": scene, "weights": w})
    chunk = render.render_encode_chunk({"scene": scene, "weights": w})
    assert len(chunk["frames"]) == 6
    for data, frame in zip(chunk["frames"], frames):
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and b"sRGB" in data[:200]
        assert np.array_equal(decode_png(data, tmp_path), frame)      # lossless, 8-bit RGB
    serial = [render.encode_frame(f, "png") for f in frames]           # no encoder threads
    assert serial == chunk["frames"]


def test_exr_frames_carry_no_time_stamp():
    frame = np.linspace(0, 1, 4 * 5 * 3, dtype=np.float32).reshape(4, 5, 3)
    first = render.encode_frame(frame, "exr")
    time.sleep(1.1)                        # the stamp, where written, has one-second steps
    assert render.encode_frame(frame, "exr") == first


def test_stage_bytes_repeat_and_do_not_depend_on_chunks_with_msaa(tmp_path, monkeypatch):
    data = sf.face(n_visemes=3, grid=10, texture_px=16)
    inputs = sf.write_inputs(data, tmp_path / "in", VISEMES, sf.sine_weights(9, 3))
    a = run_stage(tmp_path, inputs, "a", samples=4)
    again = run_stage(tmp_path, inputs, "again", samples=4)
    monkeypatch.setattr(render, "CHUNK_FRAMES", 2)
    b = run_stage(tmp_path, inputs, "b", samples=4)
    for i in range(9):
        name = f"frame_{i:05d}.png"
        ref = (a / "frames" / name).read_bytes()
        assert ref == (again / "frames" / name).read_bytes() == (b / "frames" / name).read_bytes()
