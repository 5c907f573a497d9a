"""The artefact readers and writers: what they write they read back, the same arrays give the
same bytes, and a damaged or foreign file is one line naming it and the stage to re-run."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline import InputError
from visemesh import artefacts as A
from visemesh.formats import write_npz
from visemesh.registration.generic_face import generic_face
from visemesh.texture.images import read_png, write_exr, write_png

VISEMES = ("sil", "PP", "aa")


@pytest.fixture(scope="module")
def face():
    return generic_face(4.0, 8.0)


def test_template_round_trip_is_byte_stable(face, tmp_path):
    A.write_template(tmp_path / "a.npz", face)
    A.write_template(tmp_path / "b.npz", dict(reversed(list(face.items()))))
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    template = A.read_template(tmp_path / "a.npz")
    assert template.vertices.dtype == np.float64 and template.vertices.shape[1] == 3
    assert template.landmarks.shape == (68,) and template.part.dtype == np.uint8
    assert sorted(template.arrays()) == sorted(face)
    for key, value in template.arrays().items():
        assert np.array_equal(value, face[key]) and value.dtype == face[key].dtype


def test_template_with_an_unknown_array_is_refused(face, tmp_path):
    with pytest.raises(TypeError):
        A.write_template(tmp_path / "t.npz", {**face, "colour": np.zeros(3)})


def test_fitted_mesh_round_trip_and_missing_array(face, tmp_path):
    mesh = A.FittedMesh(face["vertices"], face["faces"], face["part"], face["landmarks"])
    A.write_fitted(tmp_path / "fitted.npz", mesh)
    back = A.read_fitted(tmp_path / "fitted.npz")
    assert back.vertices.dtype == np.float32
    assert np.array_equal(back.vertices, face["vertices"].astype(np.float32))
    assert np.array_equal(back.faces, face["faces"]) and np.array_equal(back.part, face["part"])
    write_npz(
        tmp_path / "old.npz",
        {"vertices": face["vertices"], "faces": face["faces"], "part": face["part"]},
    )
    with pytest.raises(
        InputError,
        match=r"^old\.npz: not a fitted mesh \(no landmarks\); "
        r"re-run fit$",
    ):
        A.read_fitted(tmp_path / "old.npz")


def test_fitted_mesh_of_the_wrong_shape_and_a_damaged_file(tmp_path):
    write_npz(
        tmp_path / "flat.npz",
        {
            "vertices": np.zeros((4, 2)),
            "faces": np.zeros((2, 3)),
            "part": np.zeros(4, np.uint8),
            "landmarks": np.zeros(68, np.int32),
        },
    )
    with pytest.raises(InputError, match=r"flat\.npz: needs vertices \(n, 3\).*re-run fit"):
        A.read_fitted(tmp_path / "flat.npz")
    (tmp_path / "cut.npz").write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(InputError, match=r"^cut\.npz: cannot read the fitted mesh .*re-run fit$"):
        A.read_fitted(tmp_path / "cut.npz")


def test_atlas_round_trip(tmp_path):
    atlas = A.Atlas(
        np.array([[0, 0], [1, 0], [0, 1]], np.float32),
        np.array([[0, 1, 2]], np.int32),
        np.array([0, 1, 2], np.int32),
    )
    A.write_atlas(tmp_path / "atlas.npz", atlas)
    back = A.read_atlas(tmp_path / "atlas.npz")
    assert np.array_equal(back.uv, atlas.uv) and back.uv.dtype == np.float32
    write_npz(tmp_path / "half.npz", {"uv": atlas.uv, "faces_uv": atlas.faces_uv})
    with pytest.raises(
        InputError,
        match=r"half\.npz: not a UV atlas \(no vertex_of_uv\); "
        r"re-run uv_atlas",
    ):
        A.read_atlas(tmp_path / "half.npz")


def test_texture_size_and_squareness(tmp_path):
    write_exr(tmp_path / "t.exr", np.full((8, 8, 3), 0.25, np.float32), half=True)
    assert A.read_texture(tmp_path / "t.exr", 8).shape == (8, 8, 3)
    with pytest.raises(InputError, match=r"^t\.exr: 8 px, expected 16; re-run bake\[aa\]$"):
        A.read_texture(tmp_path / "t.exr", 16, "re-run bake[aa]")
    write_exr(tmp_path / "wide.exr", np.zeros((4, 8, 3), np.float32), half=True)
    with pytest.raises(InputError, match=r"wide\.exr: a square texture expected, got 8x4"):
        A.read_texture(tmp_path / "wide.exr")


def test_texture_written_with_its_preview_reads_back(tmp_path):
    texture = np.linspace(0, 1, 4 * 4 * 3, dtype=np.float32).reshape(4, 4, 3)
    A.write_texture(tmp_path / "t.exr", texture, preview=tmp_path / "t.png")
    back = A.read_texture(tmp_path / "t.exr", 4)
    assert np.allclose(back, texture, atol=1e-3)  # half floats
    preview = read_png(tmp_path / "t.png")
    assert preview.dtype == np.uint8 and preview.shape == (4, 4, 3)
    srgb = np.where(texture <= 0.0031308, 12.92 * texture, 1.055 * texture ** (1 / 2.4) - 0.055)
    assert np.abs(preview.astype(int) - np.rint(srgb * 255)).max() <= 1  # the sRGB curve
    A.write_texture(tmp_path / "u.exr", texture)
    assert (tmp_path / "u.exr").read_bytes() == (tmp_path / "t.exr").read_bytes()
    assert not (tmp_path / "u.png").exists()


def test_coverage_codes(tmp_path):
    write_png(tmp_path / "c.png", np.arange(16, dtype=np.uint8).reshape(4, 4, 1))
    assert A.read_coverage(tmp_path / "c.png", 4).tolist()[1] == [4, 5, 6, 7]
    with pytest.raises(InputError, match="coverage is not 8 px"):
        A.read_coverage(tmp_path / "c.png", 8)
    with pytest.raises(InputError, match="re-run bake for the neutral"):
        A.read_coverage(None, 4)


def test_phones_round_trip_and_refusals(tmp_path):
    phones = [
        {"start_s": 0.0, "end_s": 0.1, "phone": "SIL", "word": None},
        {"start_s": 0.1, "end_s": 0.3, "phone": "M", "word": "ma"},
    ]
    A.write_phones(tmp_path / "phones.json", phones)
    assert A.read_phones(tmp_path / "phones.json") == phones
    (tmp_path / "bad.json").write_text(json.dumps([{"start_s": 0}]))
    with pytest.raises(InputError, match=r"bad\.json: not a list of phones.*re-run segment"):
        A.read_phones(tmp_path / "bad.json")
    (tmp_path / "cut.json").write_text('[{"start_s": ')
    with pytest.raises(InputError, match=r"cut\.json: cannot read the phones"):
        A.read_phones(tmp_path / "cut.json")


def test_weights_round_trip_and_what_they_must_be(tmp_path):
    weights = np.eye(3, dtype=np.float64)[[0, 1, 2, 1]]
    A.write_weights(tmp_path / "w.npy", weights)
    back = A.read_weights(tmp_path / "w.npy", VISEMES)
    assert back.dtype == np.float32 and np.array_equal(back, weights)
    np.save(tmp_path / "two.npy", np.full((4, 2), 0.5))
    with pytest.raises(
        InputError, match=r"do not match the 3 fitted visemes \['sil', 'PP', 'aa'\]"
    ):
        A.read_weights(tmp_path / "two.npy", VISEMES)
    np.save(tmp_path / "half.npy", np.array([[1, 0, 0], [0.5, 0, 0]], float))
    with pytest.raises(InputError, match="frame 1 weights sum to 0.5000"):
        A.read_weights(tmp_path / "half.npy", VISEMES)
    np.save(tmp_path / "nan.npy", np.array([[np.nan, 0, 1]]))
    with pytest.raises(InputError, match="finite and non-negative"):
        A.read_weights(tmp_path / "nan.npy", VISEMES)


def test_camera_file_errors(tmp_path):
    with pytest.raises(InputError, match=r"calibration is not set"):
        A.read_camera(None)
    (tmp_path / "camera.json").write_text("{ not json")
    with pytest.raises(InputError, match=r"^camera\.json: not valid JSON \(line 1"):
        A.read_camera(tmp_path / "camera.json")
