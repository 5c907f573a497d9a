"""The virtual studio's subject and camera: ground truth shapes, mouth shapes, texture, photos."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest

from studio import albedo, camera, landmarks, scanner, subject
from studio.demo import session_toml, set_port
from visemesh.geometry.mesh import umeyama
from visemesh.speech.visemes import INVENTORIES
from visemesh.texture.chart import CORNER_PATCHES


def lip_gap(viseme: str) -> float:
    lm = landmarks.landmarks(viseme)
    return float(np.linalg.norm(lm[62] - lm[66]))


def mouth_width(viseme: str) -> float:
    lm = landmarks.landmarks(viseme)
    return float(np.linalg.norm(lm[48] - lm[54]))


def test_mesh_shapes_and_shared_topology():
    base = subject.mesh("sil")
    assert base.vertices.dtype == np.float64 and base.vertices.shape[1] == 3
    assert base.faces.dtype == np.int32 and base.faces.max() < len(base.vertices)
    assert base.uv.dtype == np.float32 and base.uv.min() >= 0 and base.uv.max() <= 1
    assert set(np.unique(base.part)) == {0, 1, 2, 3, 4}
    for v in INVENTORIES["mpeg4"]:
        m = subject.mesh(v)
        assert m.vertices.shape == base.vertices.shape and np.array_equal(m.faces, base.faces)


def test_head_has_face_proportions_in_the_scanner_frame():
    v = subject.mesh("sil").vertices
    size = v.max(axis=0) - v.min(axis=0)
    assert 0.13 < size[0] < 0.17 and 0.2 < size[1] < 0.26  # width, height, metres
    assert -0.49 < v[:, 2].max() < -0.45  # nose tip toward +z
    lm = landmarks.landmarks("sil")
    assert lm[30, 2] == pytest.approx(v[:, 2].max(), abs=0.004)  # landmark 30: nose tip
    assert lm[36, 0] < lm[45, 0] and lm[48, 0] < lm[54, 0]  # subject's right is -x


def test_mouth_shapes_open_close_round_and_spread():
    assert lip_gap("sil") < 0.001 and lip_gap("PP") < 0.001
    assert lip_gap("aa") > 0.012 and lip_gap("aa") > lip_gap("oh") > lip_gap("ou")
    assert mouth_width("E") > mouth_width("sil") + 0.005
    assert mouth_width("ou") < mouth_width("sil") - 0.005
    sil, ou = landmarks.landmarks("sil"), landmarks.landmarks("ou")
    assert ou[51, 2] > sil[51, 2] + 0.003  # rounded lips protrude


def test_lower_teeth_and_tongue_ride_with_the_jaw():
    sil, aa = subject.mesh("sil"), subject.mesh("aa")
    for part, moves in (
        (subject.LOWER_TEETH, True),
        (subject.TONGUE, True),
        (subject.UPPER_TEETH, False),
    ):
        sel = sil.part == part
        shift = np.linalg.norm(aa.vertices[sel] - sil.vertices[sel], axis=1).mean()
        assert (shift > 0.008) == moves


def test_texture_and_creases_depend_on_the_shape():
    sil, e = albedo.texture("sil", 256), albedo.texture("E", 256)
    assert sil.shape == (256, 256, 3) and sil.dtype == np.float32
    assert 0 <= sil.min() and sil.max() <= 1
    assert albedo.crease_depth("E")["nasolabial"] > 2 * albedo.crease_depth("sil")["nasolabial"]
    diff = np.abs(e - sil).sum(axis=2)
    assert diff.max() > 0.1 and (diff > 0.02).mean() < 0.1  # local, not global


def test_albedo_at_matches_the_texture_function():
    m = subject.mesh("aa")
    skin = np.flatnonzero(m.part == subject.SKIN)[::997]
    got = albedo.albedo_at(m.vertices[skin], "aa")
    want = albedo.albedo_uv(m.uv[skin], m.part[skin], "aa")
    assert got.shape == (len(skin), 3)
    np.testing.assert_allclose(got, want, atol=1e-9)
    teeth = m.vertices[m.part == subject.UPPER_TEETH][:3]
    np.testing.assert_allclose(
        albedo.albedo_at(teeth, "aa"), np.tile(albedo.PART_ALBEDO[subject.UPPER_TEETH], (3, 1))
    )


def test_range_image_is_noisy_holed_and_deterministic():
    grid = scanner.ScannerGrid()
    clean = scanner.range_image("sil", grid, noise_m=0, outlier_fraction=0, holes=0)
    noisy = scanner.range_image("sil", grid)
    assert 15000 < np.count_nonzero(noisy) < 40000
    both = (clean > 0) & (noisy > 0)
    err = noisy[both] - clean[both]
    inliers = np.abs(err) < 0.002
    assert 0.005 < 1 - inliers.mean() < 0.02  # ~1 % outliers
    assert np.std(err[inliers]) == pytest.approx(0.0002, rel=0.2)  # 0.2 mm noise
    assert np.count_nonzero(clean) > np.count_nonzero(noisy)  # holes
    assert np.array_equal(noisy, scanner.range_image("sil", grid))


def test_camera_photo_has_a_chart_and_a_colour_cast():
    img = camera.photo("sil")
    assert img.shape == (camera.HEIGHT, camera.WIDTH, 3) and 0 <= img.min() and img.max() <= 1
    pix = camera.chart_patch_pixels()
    assert pix.shape == (24, 2) and (pix > 20).all()
    assert (pix[:, 0] < camera.WIDTH - 20).all() and (pix[:, 1] < camera.HEIGHT - 20).all()
    assert camera.uncorrected_delta_e(img) >= 8
    assert np.array_equal(img, camera.photo("sil"))


def test_calibration_json_contract():
    cal = camera.calibration().to_json()
    assert set(cal) == {
        "width",
        "height",
        "fx",
        "fy",
        "cx",
        "cy",
        "k1",
        "k2",
        "p1",
        "p2",
        "k3",
        "rotation",
        "translation",
    }
    r = np.array(cal["rotation"])
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
    # The face centre projects near the image centre, in front of the camera.
    pix, z = camera.project(np.array([[0.0, 0.0, -0.49]]), camera.calibration())
    assert z[0] > 0.4 and 0 < pix[0, 0] < cal["width"] and 0 < pix[0, 1] < cal["height"]


def test_photo_file_is_16_bit_and_reproducible(tmp_path):
    import OpenImageIO as oiio

    img = camera.photo("PP")[:64, :96]
    for name in ("a.tif", "b.tif"):
        camera.write_photo(tmp_path / name, img)
    assert (tmp_path / "a.tif").read_bytes() == (tmp_path / "b.tif").read_bytes()
    spec = oiio.ImageInput.open(str(tmp_path / "a.tif")).spec()
    assert spec.format == oiio.UINT16 and spec.nchannels == 3


def test_session_toml_parses_and_port_can_be_set(tmp_path):
    toml = tmp_path / "session.toml"
    corners = camera.chart_patch_pixels()[[k - 1 for k in CORNER_PATCHES]]
    toml.write_text(session_toml(chart_corners=corners))
    set_port(toml, "/dev/pts/9")
    data = tomllib.loads(toml.read_text())
    assert data["capture"]["port"] == "/dev/pts/9" and data["capture"]["source"] == "serial"
    assert len(data["camera"]["chart_corners_px"]) == 4
    lm = landmarks.landmarks_json("aa", noise_m=0.0005, seed=7)
    assert lm["scheme"] == "ibug68" and len(lm["points"]) == 68
    json.dumps(lm)


def _similarity(src: np.ndarray, dst: np.ndarray):
    """The least-squares similarity transform (`visemesh.geometry.mesh.umeyama`) taking src onto dst, as a
    function."""
    scale, rot, shift = umeyama(src, dst)
    return lambda x: scale * x @ rot.T + shift


def test_subject_is_a_different_person_from_the_template():
    # Fitting the template to the studio's scans proves nothing if they are the same face.
    from scipy.spatial import cKDTree

    from visemesh.registration.generic_face import SKIN, generic_face

    template = generic_face()
    t_lm = template["vertices"][template["landmarks"]]
    s_lm = landmarks.landmarks("sil")
    inner = np.arange(17, 68)  # brows, eyes, nose, mouth: same placement rules
    to_template = _similarity(s_lm[inner], t_lm[inner])
    residual = np.linalg.norm(to_template(s_lm[inner]) - t_lm[inner], axis=1)
    assert np.sqrt((residual**2).mean()) > 0.003  # not a scaled, moved copy

    def proportions(lm):  # ratios to the interocular width
        d = lambda a, b: np.linalg.norm(lm[a] - lm[b])  # noqa: E731
        return np.array([d(36, 39), d(31, 35), d(27, 33), d(48, 54), d(33, 8)]) / d(36, 45)

    ratio = proportions(s_lm) / proportions(t_lm)  # eye, nose width, nose, mouth, chin
    assert (np.abs(ratio - 1) > 0.04).sum() >= 3
    # The surfaces differ by millimetres over the face once the landmarks are aligned.
    m = subject.mesh("sil")
    skin = to_template(m.vertices[m.part == subject.SKIN])
    t_skin = template["vertices"][template["part"] == SKIN]
    lo, hi = t_skin.min(axis=0) + 0.01, t_skin.max(axis=0) - 0.01
    face = np.all((skin[:, :2] > lo[:2]) & (skin[:, :2] < hi[:2]), axis=1) & (
        skin[:, 2] > hi[2] - 0.05
    )
    gap, _ = cKDTree(t_skin).query(skin[face])
    assert np.median(gap) > 0.002


def _demo_speech_files(folder: str) -> dict[str, bytes]:
    """In a fresh process: the demo's speech files, as build_session writes them."""
    from pathlib import Path

    from studio import demo
    from visemesh.speech.labels import write_textgrid

    spoken = demo._speech()
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    demo.write_wav(out / "speech.wav", spoken.samples, spoken.rate)
    write_textgrid(
        out / "speech.TextGrid", demo.speech_tiers(spoken.phones, spoken.words), spoken.duration_s
    )
    return {name: (out / name).read_bytes() for name in ("speech.wav", "speech.TextGrid")}


def test_demo_speech_labels_read_back_through_labels_and_segment(tmp_path):
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from pipeline import StageContext
    from stages import segment
    from studio import demo
    from visemesh.speech.labels import read_labels
    from visemesh.speech.phonemes import TABLES

    # Fresh processes, as build_session synthesises (eSpeak's output depends on what the same
    # process synthesised before): the same bytes both times.
    with ProcessPoolExecutor(max_workers=2, mp_context=mp.get_context("spawn")) as pool:
        a, b = pool.map(_demo_speech_files, [str(tmp_path / "a"), str(tmp_path / "b")])
    with ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn")) as pool:
        spoken = pool.submit(demo._speech).result()
    assert a == b
    assert 8.0 <= spoken.duration_s <= 12.0
    # Every eSpeak phoneme that is not a pause became a phone; every viseme is spoken.
    assert all(p["phone"] != "sil" for p in spoken.phones if p["espeak"])
    assert {TABLES["mpeg4"][p["phone"]] for p in spoken.phones} == set(INVENTORIES["mpeg4"])
    words = [w["word"] for w in spoken.words]
    assert " ".join(words) == " ".join(
        demo.SPEECH_TEXT.replace(",", "").replace(".", "").replace("!", "").split()
    )
    want = [(p["phone"], p["word"]) for p in spoken.phones]
    grid = tmp_path / "a" / "speech.TextGrid"
    read = read_labels(grid, spoken.duration_s)
    assert [(p["phone"], p["word"]) for p in read] == want
    starts = np.array([p["start_s"] for p in spoken.phones])
    np.testing.assert_allclose([p["start_s"] for p in read], starts, atol=1e-6)
    assert read[-1]["end_s"] == pytest.approx(spoken.duration_s, abs=1e-6)
    # The segment stage takes the labels as they are (method "labels", no alignment).
    ctx = StageContext.for_test(
        segment.STAGE,
        tmp_path / "seg",
        inputs={"audio": tmp_path / "a" / "speech.wav", "labels": grid, "transcript": None},
    )
    segment.run(ctx, segment.Params())
    phones = json.loads((tmp_path / "seg" / "phones.json").read_text())
    report = json.loads((tmp_path / "seg" / "segment.json").read_text())
    assert report["method"] == "labels"
    assert [(p["phone"], p["word"]) for p in phones] == want
    np.testing.assert_allclose([p["start_s"] for p in phones], starts, atol=1e-6)


def test_demo_command_says_where_the_outputs_are(tmp_path, monkeypatch, capsys):
    import argparse

    import pipeline.cli
    from studio import demo

    seen = {}

    def fake_build(folder):
        folder.mkdir(parents=True)
        (folder / "session.toml").write_text(session_toml())

    def fake_main(argv):  # the pipeline itself is tested elsewhere
        toml = (tmp_path / "ws" / "demo" / "session.toml").read_text()
        seen["port"] = tomllib.loads(toml)["capture"]["port"]
        seen["argv"] = argv
        (tmp_path / "ws" / "out" / "demo" / "frames").mkdir(parents=True, exist_ok=True)
        (tmp_path / "ws" / "out" / "demo" / "video.mp4").write_bytes(b"")
        return 0

    monkeypatch.setattr(demo, "build_session", fake_build)
    monkeypatch.setattr(pipeline.cli, "main", fake_main)
    args = argparse.Namespace(workspace=tmp_path / "ws", dir=None, verbose=0)
    assert demo.run_demo(args) == 0
    out = capsys.readouterr().out
    assert seen["port"].startswith("/dev/") and seen["port"] != demo.PLACEHOLDER_PORT  # the pty
    assert seen["argv"] == [
        "run",
        str(tmp_path / "ws" / "demo"),
        "--workspace",
        str(tmp_path / "ws"),
    ]
    base = tmp_path / "ws" / "out" / "demo"
    assert f"{base / 'video.mp4'}\n" in out and f"{base / 'frames'}\n" in out
    assert f"{base / 'animation.glb'}  (not made" in out
    # The session is left as built: the pty of this run is gone.
    toml = (tmp_path / "ws" / "demo" / "session.toml").read_text()
    assert tomllib.loads(toml)["capture"]["port"] == demo.PLACEHOLDER_PORT
    # Parameters reach the run, as `visemesh run --set` takes them.
    args = argparse.Namespace(
        workspace=tmp_path / "ws",
        dir=None,
        verbose=0,
        overrides=["render.samples=0", "fit.iterations_per_step=2"],
    )
    assert demo.run_demo(args) == 0
    assert seen["argv"][-4:] == ["--set", "render.samples=0", "--set", "fit.iterations_per_step=2"]


def _skin_hits(mesh, origin, target):
    """How many skin triangles the segment origin -> target crosses (Moller-Trumbore)."""
    f = mesh.faces[(mesh.part[mesh.faces] == 0).all(axis=1)]
    a, b, c = (mesh.vertices[f[:, i]] for i in range(3))
    d = target - origin
    e1, e2 = b - a, c - a
    p = np.cross(d, e2)
    det = (e1 * p).sum(1)
    ok = np.abs(det) > 1e-15
    inv = np.where(ok, 1 / np.where(ok, det, 1), 0)
    s = origin - a
    u = (s * p).sum(1) * inv
    q = np.cross(s, e1)
    v = (d * q).sum(1) * inv
    t = (e2 * q).sum(1) * inv
    return int(np.sum(ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t < 1)))


@pytest.mark.parametrize("viseme", ["aa", "oh", "E"])
def test_open_mouths_are_open_to_the_scanner(viseme):
    # The scanner looks into an open mouth: the line of sight to the middle of the opening
    # crosses no skin (a lip stretched over the gap once hid every opening from scans and photos).
    mesh, marks = subject.mesh(viseme), landmarks.landmarks(viseme)
    assert np.linalg.norm(marks[62] - marks[66]) > 0.005
    centre = (marks[62] + marks[66]) / 2 - np.array([0.0, 0.0, 0.005])  # just behind the lips
    assert _skin_hits(mesh, np.zeros(3), centre) == 0
    closed = subject.mesh("sil")
    lips = landmarks.landmarks("sil")
    assert _skin_hits(closed, np.zeros(3), (lips[62] + lips[66]) / 2 - np.array([0, 0, 0.005])) >= 1
