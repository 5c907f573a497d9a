"""generic_face: the built-in template's sizes, parts, landmarks, lip opening and teeth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.conftest import shared_data
from visemesh.registration.generic_face import generic_face
from visemesh.registration.template import boundary_loops


@pytest.fixture(scope="module")
def face():
    return generic_face()


def test_builtin_sizes_parts_and_landmarks(face):
    n = len(face["vertices"])
    assert 5000 <= n <= 15000
    assert face["vertices"].dtype == np.float64 and face["faces"].dtype == np.int32
    assert set(np.unique(face["part"])) == {0, 1, 2, 3, 4}
    lm = face["landmarks"]
    assert lm.shape == (68,) and np.all(lm >= 0) and np.all(face["part"][lm] == 0)
    v = face["vertices"][lm]
    assert v[0, 0] < 0 < v[16, 0]  # subject's right jaw at -x
    assert v[30, 2] == pytest.approx(v[:, 2].max())  # the nose tip is the most forward point
    assert 0.045 < np.linalg.norm(v[54] - v[48]) < 0.055
    # lips open slightly: 62 on the upper edge above 66 on the lower edge, distinct vertices
    assert lm[62] != lm[66] and v[62, 1] > v[66, 1]


def test_builtin_is_manifold_with_a_lip_opening(face):
    f = face["faces"]
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, c = np.unique(e, axis=0, return_counts=True)
    assert c.max() <= 2
    skin = f[np.all(face["part"][f] == 0, axis=1)]
    loops = boundary_loops(skin)
    assert any(face["landmarks"][62] in lp and face["landmarks"][66] in lp for lp in loops)


def test_builtin_upper_incisors_show_below_the_lip_line(face):
    """The upper incisors' edges 1.5-3 mm below the lip line (between iBUG 62 and 66) and
    behind the lips, the lower row's edge above theirs (an overbite): a relaxed mouth's display.
    With the edges 1 mm above the line the demo's open visemes showed a third of the teeth
    their photos show."""
    from visemesh.registration.generic_face import LOWER_TEETH, UPPER_TEETH

    v, part, lm = face["vertices"], face["part"], face["landmarks"]
    line = (v[lm[62], 1] + v[lm[66], 1]) / 2
    front = np.abs(v[:, 0]) < 0.004
    upper_edge = v[(part == UPPER_TEETH) & front, 1].min()
    lower_edge = v[(part == LOWER_TEETH) & front, 1].max()
    assert -0.003 <= upper_edge - line <= -0.0015
    assert lower_edge > upper_edge
    assert v[part == UPPER_TEETH, 2].max() < v[lm[51], 2]  # behind the upper lip's front


def _surface_samples(v, f, n=200000):
    rng = np.random.default_rng(0)
    t = v[f[rng.integers(0, len(f), n)]]
    a, b = rng.random((2, n, 1))
    flip = (a + b > 1)[:, 0]
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    return t[:, 0] + a * (t[:, 1] - t[:, 0]) + b * (t[:, 2] - t[:, 0])


def _arch_back_mm(points_mm, out_mm):
    """How far behind the row's midline front its front surface lies at |x| = out_mm."""
    front = points_mm[np.abs(points_mm[:, 0]) < 1.0, 2].max()
    return np.array(
        [front - points_mm[np.abs(np.abs(points_mm[:, 0]) - x) < 0.5, 2].max() for x in out_mm]
    )


def test_builtin_upper_arch_follows_a_real_heads(face):
    """The upper row's front curves back as ICT-FaceKit's teeth do (a model of real heads):
    within 1.5 mm out to 20 mm from the midline and 3 mm at 25 mm. A flatter arch fitted the
    demo subject's teeth better (+0.2 dB) and is 7.7 mm off ICT's at 25 mm."""
    from visemesh.registration.generic_face import UPPER_TEETH

    z = np.load(shared_data("ict-facekit", "ict_mouth.npz"))
    regions = json.loads(str(z["regions"]))
    lo, hi = regions["teeth"]
    v, f, lm = z["vertices"].astype(np.float64) * 1e3, z["faces"], z["landmarks68"]
    teeth = f[np.all((f >= lo) & (f <= hi), axis=1)]
    p = _surface_samples(v, teeth)
    line = (v[lm[62], 1] + v[lm[66], 1]) / 2
    out = (5.0, 10.0, 15.0, 20.0, 25.0)
    theirs = _arch_back_mm(p[p[:, 1] > line - 1.0], out)
    ours_f = face["faces"][np.all(face["part"][face["faces"]] == UPPER_TEETH, axis=1)]
    ours = _arch_back_mm(_surface_samples(face["vertices"] * 1e3, ours_f), out)
    assert np.all(np.abs(ours - theirs)[:4] <= 1.5), (ours, theirs)
    assert abs(ours[4] - theirs[4]) <= 3.0, (ours, theirs)


def test_builtin_incisors_sit_as_far_behind_the_lips_as_a_real_heads(face):
    """The upper row's front lies behind the upper inner lip's midpoint (iBUG 62) as far as
    ICT-FaceKit's (5.2 mm), within 1 mm; the generic face had it 1.5 mm in front, and the
    neutral's row, placed from the template, stood out through the demo subject's closed lips."""
    from visemesh.registration.generic_face import UPPER_TEETH

    z = np.load(shared_data("ict-facekit", "ict_mouth.npz"))
    lo, hi = json.loads(str(z["regions"]))["teeth"]
    v, lm = z["vertices"].astype(np.float64) * 1e3, z["landmarks68"]
    teeth = v[lo : hi + 1]
    line = (v[lm[62], 1] + v[lm[66], 1]) / 2
    upper = teeth[(teeth[:, 1] > line - 1.0) & (np.abs(teeth[:, 0]) < 2.0)]
    theirs = v[lm[62], 2] - upper[:, 2].max()
    fv = face["vertices"] * 1e3
    row = fv[(face["part"] == UPPER_TEETH) & (np.abs(fv[:, 0]) < 2.0)]
    ours = fv[face["landmarks"][62], 2] - row[:, 2].max()
    assert abs(ours - theirs) <= 1.0, (ours, theirs)
