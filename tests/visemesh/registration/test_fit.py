"""registration.fit: one viseme's fit, on the template's own skin, ICT-FaceKit and the demo."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import InputError
from tests import geometry_data as gd
from tests.geometry_data import FAST
from visemesh.geometry.mesh import closest_points_on_mesh
from visemesh.registration.fit import fit_viseme
from visemesh.registration.generic_face import generic_face
from visemesh.registration.params import Params
from visemesh.registration.regions import skin_submesh


@pytest.fixture(scope="module")
def template():
    return generic_face()


@pytest.mark.parametrize("with_landmarks", [True, False])
def test_fit_synthetic_neutral(template, with_landmarks):
    pts, nrm, truth = gd.synthetic_scan(template)
    lms = {i: truth[template["landmarks"][i]] for i in range(68)} if with_landmarks else {}
    full, report, _, faces, skin = fit_viseme(template, pts, nrm, lms, np.zeros(3), None, FAST)
    assert full.shape == template["vertices"].shape
    assert report["errors"]["face"]["mean_mm"] < 0.4
    assert report["collapsed_triangles"] < 0.01
    assert report["interior"]["poking_vertices"] == 0
    if with_landmarks:
        lm = template["landmarks"]
        err = np.linalg.norm(full[lm[48:68]] - truth[lm[48:68]], axis=1)
        assert err.max() < 0.002


def test_open_mouth_from_neutral_moves_jaw_and_teeth(template):
    pts0, n0, truth0 = gd.synthetic_scan(template)
    lm = template["landmarks"]
    lms0 = {i: truth0[lm[i]] for i in range(68)}
    neutral, *_ = fit_viseme(template, pts0, n0, lms0, np.zeros(3), None, FAST)
    pts, nrm, truth = gd.synthetic_scan(template, seed=1, jaw_deg=6.0)
    lms = {i: truth[lm[i]] for i in range(68)}
    full, report, *_ = fit_viseme(template, pts, nrm, lms, np.zeros(3), neutral, FAST)
    opening = np.linalg.norm(full[lm[62]] - full[lm[66]])
    true_open = np.linalg.norm(truth[lm[62]] - truth[lm[66]])
    assert abs(opening - true_open) < 0.002
    part = template["part"]
    drop = (neutral[part == 2] - full[part == 2])[:, 1].mean()  # lower teeth went down
    assert drop > 0.002
    assert 4.0 < report["interior"]["jaw_deg"] < 8.0  # the hinge found
    assert np.allclose(full[part == 1], neutral[part == 1], atol=0.0015)  # upper teeth stay
    assert report["interior"]["poking_vertices"] == 0


def test_fit_diverges_clearly(template):
    rng = np.random.default_rng(5)
    pts = rng.normal(0, 0.03, (5000, 3)) + [0, 0, -0.5]  # not a face
    nrm = np.tile([0.0, 0.0, 1.0], (5000, 1))
    with pytest.raises(InputError, match="^the fit diverged .* check \\[capture\\] units"):
        fit_viseme(template, pts, nrm, {}, np.zeros(3), None, FAST)


@pytest.mark.shared_data("ict-facekit")
def test_ict_open_mouth_with_landmarks(template):
    params = Params()
    lm = template["landmarks"]
    neutral = None
    from visemesh.geometry.cloud import Params as CleanParams
    from visemesh.geometry.cloud import clean

    for vis in ("sil", "aa"):
        case = gd.ict_case(vis)
        sc = case["scan"]
        good = ~np.isnan(sc["clean"][:, 0])
        # as the pipeline fits it: cleaned, with the normals cleanup estimates
        pts, nrm, _ = clean(sc["points"], np.zeros(3), CleanParams())
        lms = {i: case["landmarks"][i] for i in range(68)}
        full, report, _, faces, skin = fit_viseme(
            template, pts, nrm.astype(float), lms, np.zeros(3), neutral, params
        )
        if neutral is None:
            neutral = full
        true = case["true_landmarks"]
        # the 2 mm (1.16 and 1.11 measured; 2.0 and 2.04 before lip_landmark_prior)
        assert np.linalg.norm(full[lm[48:68]] - true[48:68], axis=1).max() < 0.002
        mouth = true[48:68].mean(0)
        near = (
            good
            & case["face_tri"][np.maximum(sc["tri"], 0)]
            & (np.linalg.norm(sc["clean"] - mouth, axis=1) < 0.025)
        )
        d, _ = closest_points_on_mesh(sc["clean"][near], skin, faces)
        assert d.mean() < 0.0006 and np.percentile(d, 95) < 0.002
        gap = np.linalg.norm(full[lm[62]] - full[lm[66]]) - np.linalg.norm(true[62] - true[66])
        assert abs(gap) < 0.002


def _ict_fit_without_landmarks(template, vis, neutral, seed=0, turn_deg=(0.0, 0.0)):
    from visemesh.geometry.cloud import Params as CleanParams
    from visemesh.geometry.cloud import clean

    case = gd.ict_case(vis, seed=seed, turn_deg=turn_deg)
    pts, nrm, _ = clean(case["scan"]["points"], np.zeros(3), CleanParams())
    full, report, *_ = fit_viseme(
        template, pts, nrm.astype(float), {}, np.zeros(3), neutral, Params()
    )
    return full, report, case["true_landmarks"]


@pytest.fixture(scope="module")
def ict_neutral_without_landmarks(template):
    return _ict_fit_without_landmarks(template, "sil", None)


@pytest.mark.shared_data("ict-facekit")
def test_ict_open_mouth_without_landmarks_finds_the_lips(template, ict_neutral_without_landmarks):
    """No landmarks: the lips come from the scan's profile (lip_features) and the jaw opens to
    the opening found. Before, the fit kept aa's jaw closed (lower inner lip 19 mm too high)
    and left the neutral's lip landmarks up to 10 mm off; the issue's target (3 mm) is not met
    yet, so this checks the gain: within 8 mm, the opening within 2 mm. The bound leaves room
    for the fit's conditioning: the same code gave 3.8 mm on one machine and 6.2 on another
    (other BLAS builds), which the real-captures issue takes up."""
    lm = template["landmarks"]
    neutral = ict_neutral_without_landmarks[0]
    for full, report, true in (
        ict_neutral_without_landmarks,
        _ict_fit_without_landmarks(template, "aa", neutral),
    ):
        assert {"ibug_62", "ibug_66"} <= set(report["profile_landmarks"])
        assert np.linalg.norm(full[lm[48:68]] - true[48:68], axis=1).max() < 0.008
        gap = np.linalg.norm(full[lm[62]] - full[lm[66]]) - np.linalg.norm(true[62] - true[66])
        assert abs(gap) < 0.002
    assert report["jaw_start_deg"] > 8.0


@pytest.mark.shared_data("ict-facekit")
def test_ict_spread_lips_without_landmarks_stretch_between_their_corners(
    template, ict_neutral_without_landmarks
):
    """ICT's "E" spreads the mouth 21 % wider. Its corners were found, but the lips between
    them kept the neutral's distance from the midline: the side lips' landmarks 4-6 mm in toward
    it (49, 53, 55, 61, 63, 65, 67) and the worst 7.3 mm off. The start is now stretched to the
    corners found and the side profiles read as much wider. The worst landmark is 5.0-5.7 mm off
    over noise draws 0-2 (4.6-7.4 mm when the reverse term drew 12,000 points by their place in
    the scan's array)."""
    lm = template["landmarks"]
    full, report, true = _ict_fit_without_landmarks(template, "E", ict_neutral_without_landmarks[0])
    assert report["corner_stretch"] > 1.15
    error = np.linalg.norm(full[lm[48:68]] - true[48:68], axis=1)
    assert error.max() < 0.0065 and error.mean() < 0.003
    # sideways, from the corners' midpoint: each lip landmark off the midline
    side = [i for i in range(48, 68) if i not in (51, 57, 62, 66)]
    centre, true_centre = full[lm[[48, 54]]].mean(0), true[[48, 54]].mean(0)
    sideways = np.abs((full[lm[side]] - centre)[:, 0] - (true[side] - true_centre)[:, 0])
    assert sideways.max() < 0.0045


@pytest.mark.shared_data("ict-facekit")
def test_ict_spread_lips_corners_found_past_teeth_close_behind_the_opening(template):
    """Another noise draw of ICT's "E": about the midline its incisors, 2-3 mm behind the lips,
    left the opening too shallow to follow, the lips' line stopped 8 mm out on one side and no
    corner was kept (lip landmarks 9.3 mm off). The opening is now followed on at its height
    where it is deep again (`_opening_ahead`). The corners come out 2.2 and 4.4 mm off (6.2 and
    1.3 mm with the reverse term's points drawn by their place in the array), the mouth's
    width, which the lips' stretch takes, within 1.1 mm (2.7)."""
    neutral = _ict_fit_without_landmarks(template, "sil", None, seed=1)[0]
    full, report, true = _ict_fit_without_landmarks(template, "E", neutral, seed=1)
    found = report["profile_landmarks"]
    assert {"ibug_48", "ibug_54"} <= set(found)
    width = np.linalg.norm(np.array(found["ibug_48"]) - np.array(found["ibug_54"]))
    assert abs(width - np.linalg.norm(true[48] - true[54])) < 0.003
    for corner in (48, 54):
        assert np.linalg.norm(np.array(found[f"ibug_{corner}"]) - true[corner]) < 0.0055
    lm = template["landmarks"]
    assert np.linalg.norm(full[lm[48:68]] - true[48:68], axis=1).max() < 0.007


@pytest.mark.shared_data("ict-facekit")
@pytest.mark.parametrize(
    "turn_deg", [(0.0, 10.0), (0.0, -20.0), (0.0, 0.0, 10.0), (0.0, 0.0, 90.0), (0.0, 0.0, 180.0)]
)
def test_ict_head_tipped_or_leaned_is_found_without_landmarks(template, turn_deg):
    """From the frontal start alone ICP lost ICT's neutral tipped back 10 degrees (subnasale
    17 mm off, lip landmarks 22 mm) and forward 20 (58 and 69 mm), leaned 10 degrees to a
    shoulder turned part of the way (7.1 and 7.3 mm), and diverged on a scan whose up is +x
    or -y (a depth camera's frame); tilted and turned starts are tried."""
    full, report, true = _ict_fit_without_landmarks(template, "sil", None, turn_deg=turn_deg)
    method = report["alignment"]["method"]
    assert ("about the view" if turn_deg[-1] >= 90 else "tilted") in method
    lm = template["landmarks"]
    assert np.linalg.norm(full[lm[33]] - true[33]) < 0.004
    assert np.linalg.norm(full[lm[48:68]] - true[48:68], axis=1).max() < 0.0065


@pytest.mark.shared_data("ict-facekit")
@pytest.mark.parametrize(
    "given", [tuple(range(27, 48)), (30, 36, 39, 42, 45, 48, 51, 54, 57, 62, 66)]
)
def test_ict_some_landmarks_fit_no_worse_than_none(template, given):
    """Eye and nose landmarks alone, or those and a sparse set on the lips: the start came from
    the landmarks (10 mm low: ICT's nose tip is not the template's), no profile found the lips
    and they ended up to 14 mm off (9 with the sparse lips), worse than with no landmarks at
    all (3.8). Now the scan's geometry gives the start and the profiles the lip landmarks not
    given."""
    from visemesh.geometry.cloud import Params as CleanParams
    from visemesh.geometry.cloud import clean

    lm = template["landmarks"]
    neutral = None
    for vis in ("sil", "aa"):
        case = gd.ict_case(vis)
        pts, nrm, _ = clean(case["scan"]["points"], np.zeros(3), CleanParams())
        lms = {i: case["landmarks"][i] for i in given}
        full, report, *_ = fit_viseme(
            template, pts, nrm.astype(float), lms, np.zeros(3), neutral, Params()
        )
        neutral = full if neutral is None else neutral
        found = set(report["profile_landmarks"])
        assert "ibug_62" in found or 62 in given
        assert not {f"ibug_{i}" for i in given} & found  # a given one wins
        error = np.linalg.norm(full[lm[48:68]] - case["true_landmarks"][48:68], axis=1)
        assert error.max() < 0.005, vis


@pytest.mark.shared_data("ict-facekit")
def test_ict_head_the_geometry_loses_is_started_from_the_landmarks_given(template):
    """Turned 35 degrees, the scan's geometry loses ICT's head (lip landmarks 59 mm off with no
    landmarks); its eye and nose landmarks, 56 mm from where that start puts them, give the
    start instead."""
    from visemesh.geometry.cloud import Params as CleanParams
    from visemesh.geometry.cloud import clean

    case = gd.ict_case("sil", turn_deg=(35.0, 0.0))
    pts, nrm, _ = clean(case["scan"]["points"], np.zeros(3), CleanParams())
    full, report, *_ = fit_viseme(
        template,
        pts,
        nrm.astype(float),
        {i: case["landmarks"][i] for i in range(27, 48)},
        np.zeros(3),
        None,
        Params(),
    )
    assert "the scan's geometry put them" in report["alignment"]["method"]
    lm = template["landmarks"]
    assert np.linalg.norm(full[lm[27:48]] - case["true_landmarks"][27:48], axis=1).max() < 0.004
    assert np.linalg.norm(full[lm[48:68]] - case["true_landmarks"][48:68], axis=1).max() < 0.02


def test_skin_beyond_the_scan_stays_smooth(template):
    # the scan stops 25 mm above the chin: the template below it keeps its shape
    pts, nrm, truth = gd.synthetic_scan(template)
    lm = template["landmarks"]
    keep = pts[:, 1] > truth[lm[8], 1] + 0.025
    lms = {i: truth[lm[i]] for i in range(17, 68)}
    full, report, _, faces, skin = fit_viseme(
        template, pts[keep], nrm[keep], lms, np.zeros(3), None, FAST
    )
    ids, _ = skin_submesh(template)
    below = truth[ids, 1] < truth[lm[8], 1] + 0.012
    edges = np.unique(
        np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1),
        axis=0,
    )
    e = edges[below[edges[:, 0]] & below[edges[:, 1]]]
    t = template["vertices"][ids]
    change = np.linalg.norm(
        (skin[e[:, 0]] - skin[e[:, 1]]) - (t[e[:, 0]] - t[e[:, 1]]) * 1.0, axis=1
    )
    # edge vectors beyond the scan keep the template's (up to the 4 % width and alignment)
    assert np.percentile(change, 95) < 0.0006
    assert report["collapsed_triangles"] < 0.01


@pytest.mark.shared_data("ict-facekit")
def test_ict_scan_with_half_a_millimetre_of_noise_fits(template):
    """Range noise of 0.5 mm (2.5 times the issue's) and no landmarks: the fit converges; it
    diverged (mean 2.7 mm, half the scan beyond 10 mm) while scan_border counted noise as
    border."""
    from visemesh.geometry.cloud import Params as CleanParams
    from visemesh.geometry.cloud import clean

    z = gd.load_ict()
    sc = gd.sample_scan(gd.ict_shape(z, "sil"), z["faces"], 0, noise_m=0.0005)
    pts, nrm, _ = clean(sc["points"], np.zeros(3), CleanParams())
    _, report, _, faces, skin = fit_viseme(
        template, pts, nrm.astype(float), {}, np.zeros(3), None, Params()
    )
    assert report["errors"]["face"]["mean_mm"] < 1.2
    # the noise-free surface about the mouth, as bench/geometry.py measures it
    v = gd.ict_shape(z, "sil")
    mouth = v[z["landmarks68"][48:68]].mean(axis=0)
    good = ~np.isnan(sc["clean"][:, 0])
    near = (
        good
        & gd.face_triangles(z)[np.maximum(sc["tri"], 0)]
        & (np.linalg.norm(sc["clean"] - mouth, axis=1) < 0.025)
    )
    d, _ = closest_points_on_mesh(sc["clean"][near], skin, faces)
    assert d.mean() < 0.001


def _demo_fits(template, visemes):
    """fit_viseme on the studio's scans (as the range finder takes them, seed 0) with the
    demo's landmarks (truth + 0.5 mm, seed 0), the neutral first: {viseme: vertices}."""
    from studio.landmarks import landmarks_json
    from studio.scanner import scan_points
    from visemesh.geometry.cloud import Params as CleanParams
    from visemesh.geometry.cloud import clean

    out, neutral = {}, None
    for vis in visemes:
        pts, nrm, _ = clean(scan_points(vis), np.zeros(3), CleanParams())
        js = landmarks_json(vis, noise_m=0.0005, seed=0)
        lms = {int(k): np.asarray(p) for k, p in js["points"].items()}
        out[vis], *_ = fit_viseme(
            template, pts, nrm.astype(float), lms, np.zeros(3), neutral, Params()
        )
        neutral = out[vis] if neutral is None else neutral
    return out


@pytest.mark.slow
def test_demo_open_lips_rims_keep_to_their_own_lip(template):
    """The demo's TH (tongue between the teeth): each inner-lip landmark of the fit within
    1.5 mm of the truth. With the rim's lips told apart by the fitted neutral's heights (its
    tucked upper rim lies below the lower one) the walks for the lower lip's rim started in
    the opening and found the upper lip: 67 went 1.5 mm up into the opening (2.1-2.4 mm off)."""
    from studio.landmarks import landmarks

    full = _demo_fits(template, ("sil", "TH"))["TH"]
    lm = template["landmarks"]
    err = np.linalg.norm(full[lm[60:68]] - landmarks("TH")[60:68], axis=1)
    assert err.max() < 0.0015, np.round(err * 1e3, 2)


@pytest.mark.slow
def test_demo_lower_lip_does_not_ride_up_onto_the_upper_teeth(template):
    """Studio subject, E from the neutral fit with the demo's landmarks: the lower lip's middle
    went down with the jaw. Started closed, its rows next to the opening found the upper teeth
    (level with the lips in E) nearer than their own lip and stayed 9-11 mm above the true
    inner-lip midpoint, with the landmark pulling one vertex down through them; the free-space
    term tucked them onto the teeth as readily as behind their own lip. Now 3.7 mm (0.5 with
    fit.jaw_start_with_landmarks, which costs the ICT scans' closed lips more)."""
    from studio.landmarks import landmarks

    lm = template["landmarks"]
    tv = template["vertices"]
    full = _demo_fits(template, ("sil", "E"))["E"]
    lower_middle = (
        (template["part"] == 0)
        & (np.abs(tv[:, 0]) < 0.008)
        & (tv[:, 1] < tv[lm[66], 1])
        & (tv[:, 1] > tv[lm[57], 1])
        & (np.abs(tv[:, 2] - tv[lm[66], 2]) < 0.01)
    )
    assert lower_middle.sum() > 20
    assert full[lower_middle, 1].max() < landmarks("E")[66][1] + 0.005


def _kinks_mm(skin, rest, faces, vertex_ids):
    """How far each of vertex_ids has moved off the mean of its neighbours, mm: the change of
    its umbrella vector from the rest shape's (a fit's cusp)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    out = []
    for v in vertex_ids:
        nb = np.r_[e[e[:, 0] == v, 1], e[e[:, 1] == v, 0]]

        def umbrella(x):
            return x[v] - x[nb].mean(axis=0)

        out.append(np.linalg.norm(umbrella(skin) - umbrella(rest)) * 1e3)
    return np.array(out)


def test_a_jaw_landmark_off_the_outline_moves_a_patch_not_a_spike(template):
    """Jaw-line landmarks 3 mm out and down from the template's outline (as the demo's true
    jaw lies beyond it): each pulls the outline about it, which stays a smooth curve; pulling
    its vertex alone draws a cusp there (the chin's spikes in the demo's frames)."""
    pts, nrm, truth = gd.synthetic_scan(template)
    lm = template["landmarks"]
    ids, _ = skin_submesh(template)
    where = {int(v): k for k, v in enumerate(ids)}
    centre = truth[lm[30]]
    lms = {i: truth[lm[i]] for i in range(17, 68)}
    for i in range(3, 14):
        out = truth[lm[i]] - centre
        out[2] = 0.0
        lms[i] = truth[lm[i]] + 0.003 * out / np.linalg.norm(out)
    jaw = [where[int(lm[i])] for i in range(3, 14)]
    kinks = {}
    for share in (0.0, Params().jaw_patch_share):
        _, _, _, faces, skin = fit_viseme(
            template,
            pts,
            nrm,
            lms,
            np.zeros(3),
            None,
            Params(
                stiffness=FAST.stiffness,
                iterations_per_step=2,
                icp_iterations=10,
                jaw_patch_share=share,
            ),
        )
        kinks[share] = _kinks_mm(skin, truth[ids], faces, jaw)
    alone, patch = kinks[0.0], kinks[Params().jaw_patch_share]
    # median 0.74 mm against 0.11, the worst 1.09 against 0.51
    assert np.median(alone) > 4.0 * np.median(patch), (alone, patch)
    assert patch.max() < 0.75, patch
