"""rendering.gltf: the GLB's root node and normals."""

from __future__ import annotations

import numpy as np

from visemesh.rendering.gltf import Params, build_gltf, vertex_normals


def test_a_head_in_a_depth_cameras_frame_is_turned_upright_by_the_root_node():
    """+y down and the face toward -z: the root node turns it to glTF's +y up, facing +z (it
    came out upside down, its back to the viewer); a head in the convention's frame gets no
    rotation."""
    from scipy.spatial.transform import Rotation

    from visemesh.geometry.head_frame import head_frame
    from visemesh.registration.generic_face import generic_face

    t = generic_face()
    flip = np.diag([1.0, -1.0, -1.0])
    v = (t["vertices"].astype(np.float64) @ flip.T).astype(np.float32)
    n = len(v)
    uv = np.zeros((n, 2), np.float32)
    args = (
        v[None],
        0,
        uv,
        t["faces"],
        np.arange(n),
        np.zeros((2, 1), np.float32),
        30.0,
        ("sil",),
        None,
    )
    axes = head_frame(v, t["landmarks"])
    node = build_gltf(*args, Params(), axes)[0]["nodes"][0]
    turned = Rotation.from_quat(node["rotation"]).apply(v) + node["translation"]
    lm = t["landmarks"]
    assert turned[lm[27], 1] > turned[lm[8], 1] + 0.05  # brow above chin: upright
    assert turned[lm[30], 2] > turned[lm[0], 2] + 0.03  # nose in front of the jaw's end
    assert np.abs((turned.min(0) + turned.max(0)) / 2).max() < 0.01  # centred
    upright = (v @ flip.T).astype(np.float32)
    node = build_gltf(upright[None], *args[1:], Params(), head_frame(upright, lm))[0]["nodes"][0]
    assert "rotation" not in node


def test_vertex_normals_of_a_flat_sheet_face_plus_z():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]], float)
    n = vertex_normals(v, np.array([[0, 1, 2]]))
    np.testing.assert_allclose(n, [[0, 0, 1]] * 4)
