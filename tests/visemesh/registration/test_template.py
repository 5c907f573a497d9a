"""registration.template: a user template read and validated."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline import InputError
from visemesh.formats import write_ply
from visemesh.registration.generic_face import generic_face
from visemesh.registration.template import load_user_template


@pytest.fixture(scope="module")
def face():
    return generic_face()


def _user(tmp_path, face, drop=None, cut=True, scale=1.0):
    """The built-in face's skin written as a user PLY + landmarks JSON."""
    skin = face["part"] == 0
    f = face["faces"][np.all(skin[face["faces"]], axis=1)]
    write_ply(tmp_path / "t.ply", face["vertices"][skin] * scale, faces=f)
    pts = {str(i): int(v) for i, v in enumerate(face["landmarks"]) if i != drop}
    if not cut:  # inner-lip points that lie on no boundary: a mesh with closed lips
        pts["62"], pts["66"] = pts["51"], pts["57"]
    (tmp_path / "t.json").write_text(json.dumps({"scheme": "ibug68", "points": pts}))
    return tmp_path / "t.ply", tmp_path / "t.json"


def test_user_template_loads(tmp_path, face):
    t = load_user_template(*_user(tmp_path, face))
    assert len(t["mouth_loop"]) > 20 and np.all(t["part"] == 0)


def test_user_template_missing_landmark(tmp_path, face):
    with pytest.raises(InputError, match=r"landmarks \[57\] .* missing"):
        load_user_template(*_user(tmp_path, face, drop=57))


def test_user_template_in_millimetres(tmp_path, face):
    with pytest.raises(InputError, match="millimetres"):
        load_user_template(*_user(tmp_path, face, scale=1000.0))


def test_user_template_non_manifold(tmp_path, face):
    mesh, lm = _user(tmp_path, face)
    from visemesh.formats import read_ply

    p = read_ply(mesh)
    extra = np.array([[p.faces[0, 0], p.faces[0, 1], p.faces[5, 2]]], np.int32)
    write_ply(mesh, p.points, faces=np.vstack([p.faces, extra, extra[:, [1, 0, 2]]]))
    with pytest.raises(InputError, match="non-manifold"):
        load_user_template(mesh, lm)


def test_user_template_without_lip_opening(tmp_path, face):
    with pytest.raises(InputError, match="no lip opening"):
        load_user_template(*_user(tmp_path, face, cut=False))
