"""The virtual studio's subject and camera: ground truth shapes, mouth shapes, texture, photos."""
from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest

from studio import camera, subject
from studio.demo import session_toml, set_port
from stages.visemes import INVENTORIES


def lip_gap(viseme: str) -> float:
    lm = subject.landmarks(viseme)
    return float(np.linalg.norm(lm[62] - lm[66]))


def mouth_width(viseme: str) -> float:
    lm = subject.landmarks(viseme)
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
    assert 0.13 < size[0] < 0.17 and 0.2 < size[1] < 0.26            # width, height, metres
    assert -0.49 < v[:, 2].max() < -0.45                               # nose tip toward +z
    lm = subject.landmarks("sil")
    assert lm[30, 2] == pytest.approx(v[:, 2].max(), abs=0.004)        # landmark 30: nose tip
    assert lm[36, 0] < lm[45, 0] and lm[48, 0] < lm[54, 0]             # subject's right is -x


def test_mouth_shapes_open_close_round_and_spread():
    assert lip_gap("sil") < 0.001 and lip_gap("PP") < 0.001
    assert lip_gap("aa") > 0.012 and lip_gap("aa") > lip_gap("oh") > lip_gap("ou")
    assert mouth_width("E") > mouth_width("sil") + 0.005
    assert mouth_width("ou") < mouth_width("sil") - 0.005
    sil, ou = subject.landmarks("sil"), subject.landmarks("ou")
    assert ou[51, 2] > sil[51, 2] + 0.003                               # rounded lips protrude


def test_lower_teeth_and_tongue_ride_with_the_jaw():
    sil, aa = subject.mesh("sil"), subject.mesh("aa")
    for part, moves in ((subject.LOWER_TEETH, True), (subject.TONGUE, True),
                        (subject.UPPER_TEETH, False)):
        sel = sil.part == part
        shift = np.linalg.norm(aa.vertices[sel] - sil.vertices[sel], axis=1).mean()
        assert (shift > 0.008) == moves


def test_texture_and_creases_depend_on_the_shape():
    sil, e = subject.texture("sil", 256), subject.texture("E", 256)
    assert sil.shape == (256, 256, 3) and sil.dtype == np.float32
    assert 0 <= sil.min() and sil.max() <= 1
    assert subject.crease_depth("E")["nasolabial"] > 2 * subject.crease_depth("sil")["nasolabial"]
    diff = np.abs(e - sil).sum(axis=2)
    assert diff.max() > 0.1 and (diff > 0.02).mean() < 0.1              # local, not global


def test_albedo_at_matches_the_texture_function():
    m = subject.mesh("aa")
    skin = np.flatnonzero(m.part == subject.SKIN)[::997]
    got = subject.albedo_at(m.vertices[skin], "aa")
    want = subject.albedo_uv(m.uv[skin], m.part[skin], "aa")
    assert got.shape == (len(skin), 3)
    np.testing.assert_allclose(got, want, atol=1e-9)
    teeth = m.vertices[m.part == subject.UPPER_TEETH][:3]
    np.testing.assert_allclose(subject.albedo_at(teeth, "aa"),
                               np.tile(subject.PART_ALBEDO[subject.UPPER_TEETH], (3, 1)))


def test_range_image_is_noisy_holed_and_deterministic():
    grid = subject.ScannerGrid()
    clean = subject.range_image("sil", grid, noise_m=0, outlier_fraction=0, holes=0)
    noisy = subject.range_image("sil", grid)
    assert 15000 < np.count_nonzero(noisy) < 40000
    both = (clean > 0) & (noisy > 0)
    err = noisy[both] - clean[both]
    inliers = np.abs(err) < 0.002
    assert 0.005 < 1 - inliers.mean() < 0.02                          # ~1 % outliers
    assert np.std(err[inliers]) == pytest.approx(0.0002, rel=0.2)      # 0.2 mm noise
    assert np.count_nonzero(clean) > np.count_nonzero(noisy)           # holes
    assert np.array_equal(noisy, subject.range_image("sil", grid))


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
    assert set(cal) == {"width", "height", "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2",
                        "k3", "rotation", "translation"}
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
    toml.write_text(session_toml(chart_corners=camera.chart_patch_pixels()[[0, 5, 23, 18]]))
    set_port(toml, "/dev/pts/9")
    data = tomllib.loads(toml.read_text())
    assert data["capture"]["port"] == "/dev/pts/9" and data["capture"]["source"] == "serial"
    assert len(data["camera"]["chart_corners_px"]) == 4
    lm = subject.landmarks_json("aa", noise_m=0.0005, seed=7)
    assert lm["scheme"] == "ibug68" and len(lm["points"]) == 68
    json.dumps(lm)
