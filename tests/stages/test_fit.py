"""fit: rigid + non-rigid fitting, interior placement, reports, bad input."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline import InputError, StageContext
from stages.fit import (STAGE, Params, closest_points_on_mesh, fit_errors, fit_viseme,
                        mouth_interior_points, skin_submesh, umeyama)
from visemesh.formats import write_ply
from visemesh.registration.generic_face import generic_face
from visemesh.formats import write_npz

from tests import geometry_data as gd

FAST = Params(stiffness=(20.0, 3.0, 0.5), iterations_per_step=2, icp_iterations=10)


@pytest.fixture(scope="module")
def template():
    return generic_face()


def _synthetic_scan(template, seed=0, jaw_deg=0.0):
    """The template's own skin, widened 4 %, the face below the lips turned open by jaw_deg
    about a hinge level with iBUG 0/16 and 80 mm behind the lips (fading in over the 30 mm
    under the mouth), sampled + noise."""
    rng = np.random.default_rng(seed)
    ids, faces = skin_submesh(template)
    v = template["vertices"][ids].copy()
    v[:, 0] *= 1.04
    lm = template["landmarks"]
    tv = template["vertices"]
    below = v[:, 1] < tv[lm[62], 1] - 0.0005
    pivot_y, pivot_z = 0.5 * (tv[lm[0], 1] + tv[lm[16], 1]), tv[lm[62], 2] - 0.080
    ang = np.radians(jaw_deg) * np.clip((0.0 - v[below, 1]) / 0.03, 0, 1)
    ry, rz = v[below, 1] - pivot_y, v[below, 2] - pivot_z
    v[below, 1] = pivot_y + ry * np.cos(ang) - rz * np.sin(ang)
    v[below, 2] = pivot_z + ry * np.sin(ang) + rz * np.cos(ang)
    v = v + [0.0, 0.0, -0.52]
    tri = v[faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(faces), 20000, p=area / area.sum())
    b = rng.dirichlet([1, 1, 1], 20000)
    pts = (tri[pick] * b[:, :, None]).sum(1)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    pts += rng.normal(0, 0.0002, pts.shape)
    full = template["vertices"].copy()
    full[ids] = v
    return pts, fn[pick], full


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(30, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    s, r, t = umeyama(a, 1.3 * a @ q.T + [1, 2, 3])
    assert s == pytest.approx(1.3) and np.allclose(r, q) and np.allclose(t, [1, 2, 3])


def test_closest_points_on_mesh_reference():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2]])
    d, p = closest_points_on_mesh(np.array([[0.2, 0.2, 0.5], [2, 0, 0], [-1, -1, 0]]), v, f)
    assert np.allclose(d, [0.5, 1.0, np.sqrt(2)]) and np.allclose(p[0], [0.2, 0.2, 0])


@pytest.mark.parametrize("with_landmarks", [True, False])
def test_fit_synthetic_neutral(template, with_landmarks):
    pts, nrm, truth = _synthetic_scan(template)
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
    pts0, n0, truth0 = _synthetic_scan(template)
    lm = template["landmarks"]
    lms0 = {i: truth0[lm[i]] for i in range(68)}
    neutral, *_ = fit_viseme(template, pts0, n0, lms0, np.zeros(3), None, FAST)
    pts, nrm, truth = _synthetic_scan(template, seed=1, jaw_deg=6.0)
    lms = {i: truth[lm[i]] for i in range(68)}
    full, report, *_ = fit_viseme(template, pts, nrm, lms, np.zeros(3), neutral, FAST)
    opening = np.linalg.norm(full[lm[62]] - full[lm[66]])
    true_open = np.linalg.norm(truth[lm[62]] - truth[lm[66]])
    assert abs(opening - true_open) < 0.002
    part = template["part"]
    drop = (neutral[part == 2] - full[part == 2])[:, 1].mean()     # lower teeth went down
    assert drop > 0.002
    assert 4.0 < report["interior"]["jaw_deg"] < 8.0                  # the hinge found
    assert np.allclose(full[part == 1], neutral[part == 1], atol=0.0015)   # upper teeth stay
    assert report["interior"]["poking_vertices"] == 0


def test_stage_outputs_and_errors(tmp_path, template):
    pts, nrm, truth = _synthetic_scan(template)
    write_ply(tmp_path / "scan.ply", pts, normals=nrm)
    write_npz(tmp_path / "template.npz", template)
    (tmp_path / "lm.json").write_text(json.dumps({"scheme": "ibug68", "points": {}}))
    (tmp_path / "scanner.json").write_text(json.dumps({"position_m": [0, 0, 0]}))
    inputs = {"clean_scan": tmp_path / "scan.ply", "template": tmp_path / "template.npz",
              "landmarks": tmp_path / "lm.json", "scanner": tmp_path / "scanner.json",
              "neutral": None}
    ctx = StageContext.for_test(STAGE, tmp_path / "out", inputs=inputs, item="sil")
    STAGE.run(ctx, FAST)
    with np.load(tmp_path / "out" / "fitted.npz") as z:
        assert z["vertices"].dtype == np.float32
        assert np.array_equal(z["faces"], template["faces"])
    rep = json.loads((tmp_path / "out" / "fit.json").read_text())
    assert rep["landmark_source"].startswith("the scan's profile")   # none given
    assert {"mean_mm", "p95_mm", "max_mm"} <= set(rep["errors"]["lips"])
    lmj = json.loads((tmp_path / "out" / "landmarks.json").read_text())
    assert lmj["scheme"] == "ibug68" and len(lmj["points"]) == 68
    assert (tmp_path / "out" / "fit_error.png").stat().st_size > 1000
    write_ply(tmp_path / "few.ply", pts[:100], normals=nrm[:100])
    ctx = StageContext.for_test(STAGE, tmp_path / "bad",
                                inputs={**inputs, "clean_scan": tmp_path / "few.ply"}, item="aa")
    with pytest.raises(InputError, match="100 points"):
        STAGE.run(ctx, FAST)


def test_fit_diverges_clearly(template):
    rng = np.random.default_rng(5)
    pts = rng.normal(0, 0.05, (5000, 3)) + [0, 0, -0.5]        # not a face
    nrm = np.tile([0.0, 0.0, 1.0], (5000, 1))
    with pytest.raises(InputError, match="fit\\[aa\\]: the fit diverged"):
        fit_viseme(template, pts, nrm, {}, np.zeros(3), None, FAST, "fit[aa]")


@pytest.mark.shared_data("ict-facekit")
def test_ict_open_mouth_with_landmarks(template):
    params = Params()
    lm = template["landmarks"]
    neutral = None
    from stages.cleanup import Params as CleanParams, clean
    for vis in ("sil", "aa"):
        case = gd.ict_case(vis)
        sc = case["scan"]
        good = ~np.isnan(sc["clean"][:, 0])
        # as the pipeline fits it: cleaned, with the normals cleanup estimates
        pts, nrm, _ = clean(sc["points"], np.zeros(3), CleanParams())
        lms = {i: case["landmarks"][i] for i in range(68)}
        full, report, _, faces, skin = fit_viseme(template, pts, nrm.astype(float), lms,
                                                  np.zeros(3), neutral, params)
        if neutral is None:
            neutral = full
        true = case["true_landmarks"]
        # the 2 mm (1.16 and 1.11 measured; 2.0 and 2.04 before lip_landmark_prior)
        assert np.linalg.norm(full[lm[48:68]] - true[48:68], axis=1).max() < 0.002
        mouth = true[48:68].mean(0)
        near = good & case["face_tri"][np.maximum(sc["tri"], 0)] & (
            np.linalg.norm(sc["clean"] - mouth, axis=1) < 0.025)
        d, _ = closest_points_on_mesh(sc["clean"][near], skin, faces)
        assert d.mean() < 0.0006 and np.percentile(d, 95) < 0.002
        gap = np.linalg.norm(full[lm[62]] - full[lm[66]]) - np.linalg.norm(true[62] - true[66])
        assert abs(gap) < 0.002


def _ict_fit_without_landmarks(template, vis, neutral, seed=0, turn_deg=(0.0, 0.0)):
    from stages.cleanup import Params as CleanParams, clean
    case = gd.ict_case(vis, seed=seed, turn_deg=turn_deg)
    pts, nrm, _ = clean(case["scan"]["points"], np.zeros(3), CleanParams())
    full, report, *_ = fit_viseme(template, pts, nrm.astype(float), {}, np.zeros(3), neutral,
                                  Params())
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
    for full, report, true in (ict_neutral_without_landmarks,
                               _ict_fit_without_landmarks(template, "aa", neutral)):
        assert {"ibug_62", "ibug_66"} <= set(report["profile_landmarks"])
        assert np.linalg.norm(full[lm[48:68]] - true[48:68], axis=1).max() < 0.008
        gap = np.linalg.norm(full[lm[62]] - full[lm[66]]) - np.linalg.norm(true[62] - true[66])
        assert abs(gap) < 0.002
    assert report["jaw_start_deg"] > 8.0


@pytest.mark.shared_data("ict-facekit")
def test_ict_spread_lips_without_landmarks_stretch_between_their_corners(
        template, ict_neutral_without_landmarks):
    """ICT's "E" spreads the mouth 21 % wider. Its corners were found, but the lips between
    them kept the neutral's distance from the midline: the side lips' landmarks 4-6 mm in toward
    it (49, 53, 55, 61, 63, 65, 67) and the worst 7.3 mm off. The start is now stretched to the
    corners found and the side profiles read as much wider."""
    lm = template["landmarks"]
    full, report, true = _ict_fit_without_landmarks(template, "E",
                                                    ict_neutral_without_landmarks[0])
    assert report["corner_stretch"] > 1.15
    error = np.linalg.norm(full[lm[48:68]] - true[48:68], axis=1)
    assert error.max() < 0.0055 and error.mean() < 0.003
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
    where it is deep again (`_opening_ahead`). Its right corner still comes out 6 mm off (the
    line runs on 4 mm too wide and low), the left one within 2 mm: the mouth's width, which
    the lips' stretch takes, within 3 mm."""
    neutral = _ict_fit_without_landmarks(template, "sil", None, seed=1)[0]
    full, report, true = _ict_fit_without_landmarks(template, "E", neutral, seed=1)
    found = report["profile_landmarks"]
    assert {"ibug_48", "ibug_54"} <= set(found)
    width = np.linalg.norm(np.array(found["ibug_48"]) - np.array(found["ibug_54"]))
    assert abs(width - np.linalg.norm(true[48] - true[54])) < 0.003
    assert np.linalg.norm(np.array(found["ibug_54"]) - true[54]) < 0.0025
    lm = template["landmarks"]
    assert np.linalg.norm(full[lm[48:68]] - true[48:68], axis=1).max() < 0.007


@pytest.mark.shared_data("ict-facekit")
@pytest.mark.parametrize("turn_deg", [(0.0, 10.0), (0.0, -20.0), (0.0, 0.0, 10.0),
                                      (0.0, 0.0, 90.0), (0.0, 0.0, 180.0)])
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
@pytest.mark.parametrize("given", [tuple(range(27, 48)), (30, 36, 39, 42, 45, 48, 51, 54, 57,
                                                          62, 66)])
def test_ict_some_landmarks_fit_no_worse_than_none(template, given):
    """Eye and nose landmarks alone, or those and a sparse set on the lips: the start came from
    the landmarks (10 mm low: ICT's nose tip is not the template's), no profile found the lips
    and they ended up to 14 mm off (9 with the sparse lips), worse than with no landmarks at
    all (3.8). Now the scan's geometry gives the start and the profiles the lip landmarks not
    given."""
    from stages.cleanup import Params as CleanParams, clean
    lm = template["landmarks"]
    neutral = None
    for vis in ("sil", "aa"):
        case = gd.ict_case(vis)
        pts, nrm, _ = clean(case["scan"]["points"], np.zeros(3), CleanParams())
        lms = {i: case["landmarks"][i] for i in given}
        full, report, *_ = fit_viseme(template, pts, nrm.astype(float), lms, np.zeros(3),
                                      neutral, Params())
        neutral = full if neutral is None else neutral
        found = set(report["profile_landmarks"])
        assert "ibug_62" in found or 62 in given
        assert not {f"ibug_{i}" for i in given} & found        # a given one wins
        error = np.linalg.norm(full[lm[48:68]] - case["true_landmarks"][48:68], axis=1)
        assert error.max() < 0.005, vis


@pytest.mark.shared_data("ict-facekit")
def test_ict_head_the_geometry_loses_is_started_from_the_landmarks_given(template):
    """Turned 35 degrees, the scan's geometry loses ICT's head (lip landmarks 59 mm off with no
    landmarks); its eye and nose landmarks, 56 mm from where that start puts them, give the
    start instead."""
    from stages.cleanup import Params as CleanParams, clean
    case = gd.ict_case("sil", turn_deg=(35.0, 0.0))
    pts, nrm, _ = clean(case["scan"]["points"], np.zeros(3), CleanParams())
    full, report, *_ = fit_viseme(template, pts, nrm.astype(float),
                                  {i: case["landmarks"][i] for i in range(27, 48)},
                                  np.zeros(3), None, Params())
    assert "the scan's geometry put them" in report["alignment"]["method"]
    lm = template["landmarks"]
    assert np.linalg.norm(full[lm[27:48]] - case["true_landmarks"][27:48], axis=1).max() < 0.004
    assert np.linalg.norm(full[lm[48:68]] - case["true_landmarks"][48:68], axis=1).max() < 0.02


def test_stretch_to_corners_scales_the_lips_sideways_and_leaves_the_face(template):
    """Corners found 20 % further apart about a midpoint 1 mm to the left: the lips' distances
    from the mouth's centre grow by 1.2 about the new centre, the nose and the chin stay."""
    from stages.fit import stretch_to_corners, template_regions
    ids, _ = skin_submesh(template)
    remap = -np.ones(len(template["part"]), np.int64)
    remap[ids] = np.arange(len(ids))
    lm = remap[template["landmarks"]]
    skin = template["vertices"][ids].astype(np.float64)
    regions = template_regions(skin, lm, 0.012)
    axes = (np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]))
    centre = 0.5 * (skin[lm[48], 0] + skin[lm[54], 0])
    moved = centre + 0.001
    right, left = skin[lm[48]].copy(), skin[lm[54]].copy()
    right[0] = moved + 1.2 * (right[0] - centre)
    left[0] = moved + 1.2 * (left[0] - centre)
    out, factor = stretch_to_corners(skin, lm, regions, right, left, axes)
    assert factor == pytest.approx(1.2, abs=1e-4)
    assert np.allclose(out[lm[[48, 54]]], [right, left], atol=1e-9)
    for i in (49, 59, 61, 67, 53, 55, 63, 65):            # both sides of the lips
        assert out[lm[i], 0] - moved == pytest.approx(1.2 * (skin[lm[i], 0] - centre), abs=2e-4)
    assert np.allclose(out[:, 1:], skin[:, 1:])          # sideways only
    assert np.allclose(out[lm[[30, 8, 0, 16]]], skin[lm[[30, 8, 0, 16]]])


def test_mouth_interior_points_are_those_seen_through_the_opening():
    # an elliptic inner-lip loop 30 x 10 mm at z = 0, looking along +z
    a = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    loop = np.stack([0.015 * np.cos(a), 0.005 * np.sin(a), np.zeros_like(a)], axis=1)
    pts = np.array([[0.0, 0.0, -0.006],        # teeth behind the opening
                    [0.0, 0.001, 0.0005],       # level with the lips, well inside the loop
                    [0.0, 0.0049, 0.0],         # on the lip's edge: lip, not mouth
                    [0.0, 0.009, -0.006]])      # outside the loop (behind the upper lip)
    got = mouth_interior_points(pts, loop, np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]))
    assert got.tolist() == [True, True, False, False]


def test_fit_errors_measure_mouth_points_apart():
    # a flat skin with a square hole; points seen through it lie 5 mm behind
    g = np.linspace(-0.02, 0.02, 21)
    xx, yy = np.meshgrid(g, g)
    v = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], axis=1)
    f = []
    for i in range(20):
        for j in range(20):
            k = i * 21 + j
            if abs(g[j] + 0.001) < 0.006 and abs(g[i] + 0.001) < 0.006:
                continue                                   # the opening
            f += [(k, k + 1, k + 22), (k, k + 22, k + 21)]
    f = np.array(f)
    rng = np.random.default_rng(0)
    skin_pts = np.column_stack([rng.uniform(-0.018, 0.018, (400, 2)), np.zeros(400)])
    skin_pts = skin_pts[np.max(np.abs(skin_pts[:, :2]), axis=1) > 0.008]
    mouth = np.column_stack([rng.uniform(-0.004, 0.004, (50, 2)), np.full(50, -0.005)])
    scan = np.vstack([skin_pts, mouth])
    inside = np.r_[np.zeros(len(skin_pts), bool), np.ones(50, bool)]
    lips = np.ones(len(v), bool)
    with_mouth, _ = fit_errors(scan, v, f, lips)
    apart, _ = fit_errors(scan, v, f, lips, inside)
    assert with_mouth["lips"]["p95_mm"] > 3.0            # the teeth counted against the skin
    assert apart["lips"]["p95_mm"] < 1e-6 and apart["mouth_interior_points"] == 50


def test_skin_beyond_the_scan_stays_smooth(template):
    # the scan stops 25 mm above the chin: the template below it keeps its shape
    pts, nrm, truth = _synthetic_scan(template)
    lm = template["landmarks"]
    keep = pts[:, 1] > truth[lm[8], 1] + 0.025
    lms = {i: truth[lm[i]] for i in range(17, 68)}
    full, report, _, faces, skin = fit_viseme(template, pts[keep], nrm[keep], lms, np.zeros(3),
                                              None, FAST)
    ids, _ = skin_submesh(template)
    below = truth[ids, 1] < truth[lm[8], 1] + 0.012
    edges = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]],
                                              faces[:, [2, 0]]]), axis=1), axis=0)
    e = edges[below[edges[:, 0]] & below[edges[:, 1]]]
    t = template["vertices"][ids]
    change = np.linalg.norm((skin[e[:, 0]] - skin[e[:, 1]]) - (t[e[:, 0]] - t[e[:, 1]]) * 1.0,
                            axis=1)
    # edge vectors beyond the scan keep the template's (up to the 4 % width and alignment)
    assert np.percentile(change, 95) < 0.0006
    assert report["collapsed_triangles"] < 0.01


def test_scan_border_ignores_range_noise_along_the_normal():
    """A 60 x 60 mm patch seen as a range image (a 1 mm grid) with 0.4 mm of range noise: only
    its rim is border. Without the normals the noise alone flagged a quarter of the inside
    (and the fit of a noisy ICT scan diverged)."""
    from stages.fit import scan_border
    rng = np.random.default_rng(2)
    g = np.arange(-0.03, 0.0301, 0.001)
    xx, yy = np.meshgrid(g, g)
    xy = np.c_[xx.ravel(), yy.ravel()] + rng.normal(0, 1e-4, (xx.size, 2))
    pts = np.c_[xy, rng.normal(0, 0.0004, len(xy))]
    normals = np.tile([0.0, 0.0, 1.0], (len(xy), 1))
    inside = np.max(np.abs(xy), axis=1) < 0.025
    rim = np.max(np.abs(xy), axis=1) > 0.0295
    with_normals = scan_border(pts, 12, normals)
    assert with_normals[inside].mean() < 0.02 and with_normals[rim].mean() > 0.9
    assert scan_border(pts, 12)[inside].mean() > 0.1


@pytest.mark.shared_data("ict-facekit")
def test_ict_scan_with_half_a_millimetre_of_noise_fits(template):
    """Range noise of 0.5 mm (2.5 times the issue's) and no landmarks: the fit converges; it
    diverged (mean 2.7 mm, half the scan beyond 10 mm) while scan_border counted noise as
    border."""
    from stages.cleanup import Params as CleanParams, clean
    z = gd.load_ict()
    sc = gd.sample_scan(gd.ict_shape(z, "sil"), z["faces"], 0, noise_m=0.0005)
    pts, nrm, _ = clean(sc["points"], np.zeros(3), CleanParams())
    _, report, _, faces, skin = fit_viseme(template, pts, nrm.astype(float), {}, np.zeros(3),
                                           None, Params())
    assert report["errors"]["face"]["mean_mm"] < 1.2
    # the noise-free surface about the mouth, as bench/geometry.py measures it
    v = gd.ict_shape(z, "sil")
    mouth = v[z["landmarks68"][48:68]].mean(axis=0)
    good = ~np.isnan(sc["clean"][:, 0])
    near = good & gd.face_triangles(z)[np.maximum(sc["tri"], 0)] & (
        np.linalg.norm(sc["clean"] - mouth, axis=1) < 0.025)
    d, _ = closest_points_on_mesh(sc["clean"][near], skin, faces)
    assert d.mean() < 0.001


def test_free_space_tucks_a_vertex_the_scanner_saw_past_behind_the_edge():
    """A lower lip (a plane at 0.5 m, below y = 0) and the back of the mouth 5 cm behind it,
    seen through the opening above: a lip vertex standing 3 mm up in the opening, at the lip's
    depth, is where the scanner saw the back wall; it goes behind the lip's edge on the ray of
    the edge, at its own distance. Vertices on the lip or behind the wall stay."""
    from stages.fit import FreeSpace
    y, x = np.meshgrid(np.arange(-0.02, 0.02, 0.0005), np.arange(-0.01, 0.01, 0.0005))
    x, y = x.ravel(), y.ravel()
    lip = y < 0
    scan = np.c_[x, y, np.where(lip, -0.5, -0.55) * np.ones_like(x)]
    free = FreeSpace(scan, np.zeros(3), np.array([0.0, 1.0, 0.0]), 0.002, 0.004)
    verts = np.array([[0.0, 0.003, -0.5], [0.0, -0.005, -0.5], [0.0, 0.003, -0.56]])
    ids, targets = free.tuck(verts, np.array([-1.0, -1.0, -1.0]))
    assert ids.tolist() == [0]
    t = targets[0]
    assert -0.0012 < t[1] < 0.0 and abs(t[0]) < 0.0006
    assert abs(np.linalg.norm(t) - np.linalg.norm(verts[0])) < 1e-9   # its own distance
    assert abs(t[2] + 0.5) < 0.0005


def test_free_space_counts_a_ray_onto_the_mouth_interior_as_seen_past():
    """The upper teeth 1.5 mm behind a lower-lip vertex are within the free-space tolerance (2
    mm), so by depth alone the scanner did not see past it. Told that those points are the
    mouth's interior, it did, and its target is behind the lip's edge, not on the teeth."""
    from stages.fit import FreeSpace
    y, x = np.meshgrid(np.arange(-0.02, 0.02, 0.0005), np.arange(-0.01, 0.01, 0.0005))
    x, y = x.ravel(), y.ravel()
    lip = y < 0
    scan = np.c_[x, y, np.where(lip, -0.5, -0.5035) * np.ones_like(x)]
    free = FreeSpace(scan, np.zeros(3), np.array([0.0, 1.0, 0.0]), 0.002, 0.004)
    vertex = np.array([[0.0, 0.002, -0.502]])
    ids, _ = free.tuck(vertex, np.array([-1.0]))
    assert ids.tolist() == []
    ids, targets = free.tuck(vertex, np.array([-1.0]), interior=~lip)
    assert ids.tolist() == [0]
    assert -0.0012 < targets[0, 1] < 0.0            # just behind the lip's edge at y = 0


def _open_mouth_scan(leak: bool = False) -> np.ndarray:
    """An open mouth on a 0.5 mm image grid seen from the origin down -z (image plane at 0.5 m):
    upper lip (z = -0.5) down to the image row b = 0, the upper teeth 8 mm behind it in the
    three rows below, the back of the mouth (-0.55) down to b = -8 mm, the lower lip (-0.503)
    from b = -8.5 mm down. leak: a tenth of the lower lip's samples lie 20 mm behind it
    instead (what ICT's sampling lets through a lip)."""
    b, a = np.meshgrid(np.arange(-40, 24) * 0.0005, np.arange(-20, 20) * 0.0005)
    a, b = a.ravel(), b.ravel()
    depth = np.select([b > -0.00025, b > -0.00175, b > -0.00825], [0.5, 0.508, 0.55], 0.503)
    if leak:
        lower = np.flatnonzero(b <= -0.008)
        depth[lower[::10]] += 0.02
    return np.c_[a * depth / 0.5, b * depth / 0.5, -depth]


def test_lip_edges_in_view_finds_each_lips_edge():
    """Rim vertices standing 3 mm into the opening get the last sample of their own lip: the
    upper lip's at y = 0 (not the teeth just below it, which are level with the lips in the
    image), the lower lip's at b = -8.5 mm (y = -8.55 at its depth), also with samples of what
    lies behind leaking through the lower lip. A closed mouth has no edge; neither has a
    corner (side 0)."""
    from stages.fit import lip_edges_in_view
    axes = (np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]))
    rim = np.array([[0.0, -0.003, -0.5], [0.0, -0.005, -0.503], [0.004, -0.004, -0.5]])
    side = np.array([1.0, -1.0, 0.0])
    for leak in (False, True):
        scan = _open_mouth_scan(leak)
        ids, edge = lip_edges_in_view(scan, np.zeros(3), axes, rim, side, 0.001, 0.006, 0.003)
        assert ids.tolist() == [0, 1]
        assert abs(edge[0, 1]) < 1e-9 and abs(edge[0, 2] + 0.5) < 1e-9
        assert edge[1, 1] == pytest.approx(-0.0085 * 0.503 / 0.5) and edge[1, 2] == -0.503
    b, a = np.meshgrid(np.arange(-40, 24) * 0.0005, np.arange(-20, 20) * 0.0005)
    closed = np.c_[a.ravel(), b.ravel(), np.full(a.size, -0.5)]
    ids, _ = lip_edges_in_view(closed, np.zeros(3), axes, rim, side, 0.001, 0.006, 0.003)
    assert ids.tolist() == []


def test_loop_sides_split_the_template_loop_at_its_corners(template):
    """The generic template's inner-lip loop: 61-63 on the upper lip's arc, 65-67 on the lower
    lip's, the corners 60 and 64 on neither."""
    from stages.fit import loop_sides, skin_mouth_loop, skin_submesh
    ids, _ = skin_submesh(template)
    loop = skin_mouth_loop(template, ids)
    remap = -np.ones(len(template["part"]), np.int64)
    remap[ids] = np.arange(len(ids))
    side = loop_sides(template["vertices"][ids][loop],
                      (np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])))
    at = {k: side[list(loop).index(remap[template["landmarks"][k]])] for k in range(60, 68)}
    assert [at[k] for k in (61, 62, 63)] == [1.0] * 3
    assert [at[k] for k in (65, 66, 67)] == [-1.0] * 3
    assert at[60] == at[64] == 0.0
    assert (side == 1.0).sum() == (side == -1.0).sum() == len(loop) // 2 - 1


def _lip_reference(template):
    from stages.fit import LIP_LANDMARKS
    return template["vertices"][template["landmarks"][list(LIP_LANDMARKS)]].astype(float)


def test_lip_landmark_prior_averages_independent_landmark_noise(template):
    """The lip landmarks moved as a jaw opens them (the lower lip down, more at the middle) and
    perturbed by 1.5 mm as the issue's ICT landmarks are: after the prior they lie nearer the
    truth on average (the noise partly cancels between neighbours, mirror partners and the
    corners' pairs)."""
    from stages.fit import lip_landmark_prior
    ref = _lip_reference(template)
    lateral = np.array([1.0, 0.0, 0.0])
    lower = ref[:, 1] < ref[:, 1].mean()
    true = ref.copy()
    true[lower, 1] -= 0.004 + 0.003 * np.cos(np.pi * ref[lower, 0] / 0.05)
    rng = np.random.default_rng(5)
    before, after = [], []
    for _ in range(200):
        given = true + rng.normal(0, 0.0015 / np.sqrt(3), true.shape)
        out = lip_landmark_prior(given, ref, lateral, Params())
        before.append(np.linalg.norm(given - true, axis=1).mean())
        after.append(np.linalg.norm(out - true, axis=1).mean())
    assert np.mean(after) < 0.85 * np.mean(before)
    off = Params(lip_contour_smoothing=0.0, lip_symmetry=0.0, lip_corner_pairing=0.0)
    assert np.allclose(lip_landmark_prior(given, ref, lateral, off), given)


def test_lip_landmark_prior_keeps_a_real_departure(template):
    """Noise-free landmarks where the lower inner lip's midpoint (iBUG 66) alone went 8 mm down
    (a wide "aa" bends the inner contour that sharply): no landmark moves a millimetre."""
    from stages.fit import lip_landmark_prior
    ref = _lip_reference(template)
    true = ref.copy()
    true[66 - 48, 1] -= 0.008
    out = lip_landmark_prior(true, ref, np.array([1.0, 0.0, 0.0]), Params())
    assert np.linalg.norm(out - true, axis=1).max() < 0.001


def test_onto_scan_moves_a_landmark_along_the_normal_only():
    """A plane scan (1 mm grid at z = 0): a landmark 0.8 mm in front of it lands on it where it
    was across it; one 5 mm off (beyond reach) stays."""
    from stages.fit import onto_scan
    g = np.arange(-0.02, 0.0201, 0.001)
    xx, yy = np.meshgrid(g, g)
    scan = np.c_[xx.ravel(), yy.ravel(), np.zeros(xx.size)]
    normals = np.tile([0.0, 0.0, 1.0], (len(scan), 1))
    pts = np.array([[0.0023, -0.0041, 0.0008], [0.0, 0.0, 0.005]])
    out, moved = onto_scan(pts, scan, normals, 0.002)
    assert moved == 1
    assert np.allclose(out[0], [0.0023, -0.0041, 0.0], atol=1e-9)
    assert np.array_equal(out[1], pts[1])


def test_lip_edge_height_finds_an_open_lips_edge_and_not_the_tongue():
    """A mouth 10 mm open seen from the front (sheets at z = 0, 0.5 mm grid): the upper lip
    ends at y = 0, the lower at y = -10 mm. A given 62 0.8 mm too high is 0.8 mm above its edge;
    with a tongue out between the lips 3.5 mm above the lower lip, the lower lip's 66 gets no
    edge (the tongue's is too far to be its own)."""
    from stages.fit import lip_edge_height
    g = np.arange(-0.01, 0.01, 0.0005)
    xx, yy = np.meshgrid(g, np.arange(-0.02, 0.01, 0.0005))
    x, y = xx.ravel(), yy.ravel()
    lips = (y >= -1e-9) | (y <= -0.010 + 1e-9)
    scan = np.c_[x[lips], y[lips], np.zeros(lips.sum())]
    axes = (np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]))
    assert lip_edge_height(np.array([0.0, 0.0008, 0.0]), scan, axes, -1.0) == pytest.approx(
        -0.0008, abs=1e-6)
    assert lip_edge_height(np.array([0.0, -0.0112, 0.0]), scan, axes, 1.0) == pytest.approx(
        0.0012, abs=1e-6)
    tongue = (np.abs(x) < 0.005) & (y > -0.010 + 1e-9) & (y <= -0.0065 + 1e-9)
    with_tongue = np.r_[scan, np.c_[x[tongue], y[tongue], np.zeros(tongue.sum())]]
    assert lip_edge_height(np.array([0.0, -0.0102, 0.0]), with_tongue, axes, 1.0) is None
    assert lip_edge_height(np.array([0.0, 0.05, 0.0]), scan, axes, 1.0) is None   # nothing there


def _demo_fits(template, visemes):
    """fit_viseme on the studio's scans (as the range finder takes them, seed 0) with the
    demo's landmarks (truth + 0.5 mm, seed 0), the neutral first: {viseme: vertices}."""
    from stages.cleanup import Params as CleanParams, clean
    from studio.subject import ScannerGrid, landmarks_json, range_image
    g = ScannerGrid()
    out, neutral = {}, None
    for vis in visemes:
        depth = range_image(vis, g, seed=0)
        rows, cols = np.nonzero(depth)
        d = depth[rows, cols]
        raw = np.stack([(cols - g.cx) / g.fx * d, -(rows - g.cy) / g.fy * d, -d], axis=1)
        pts, nrm, _ = clean(raw, np.zeros(3), CleanParams())
        js = landmarks_json(vis, noise_m=0.0005, seed=0)
        lms = {int(k): np.asarray(p) for k, p in js["points"].items()}
        out[vis], *_ = fit_viseme(template, pts, nrm.astype(float), lms, np.zeros(3), neutral,
                                  Params())
        neutral = out[vis] if neutral is None else neutral
    return out


@pytest.mark.slow
def test_demo_open_lips_rims_keep_to_their_own_lip(template):
    """The demo's TH (tongue between the teeth): each inner-lip landmark of the fit within
    1.5 mm of the truth. With the rim's lips told apart by the fitted neutral's heights (its
    tucked upper rim lies below the lower one) the walks for the lower lip's rim started in
    the opening and found the upper lip: 67 went 1.5 mm up into the opening (2.1-2.4 mm off)."""
    from studio.subject import landmarks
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
    from studio.subject import landmarks
    lm = template["landmarks"]
    tv = template["vertices"]
    full = _demo_fits(template, ("sil", "E"))["E"]
    lower_middle = (template["part"] == 0) & (np.abs(tv[:, 0]) < 0.008) \
        & (tv[:, 1] < tv[lm[66], 1]) & (tv[:, 1] > tv[lm[57], 1]) \
        & (np.abs(tv[:, 2] - tv[lm[66], 2]) < 0.01)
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
        umbrella = lambda x: x[v] - x[nb].mean(axis=0)
        out.append(np.linalg.norm(umbrella(skin) - umbrella(rest)) * 1e3)
    return np.array(out)


def test_a_jaw_landmark_off_the_outline_moves_a_patch_not_a_spike(template):
    """Jaw-line landmarks 3 mm out and down from the template's outline (as the demo's true
    jaw lies beyond it): each pulls the outline about it, which stays a smooth curve; pulling
    its vertex alone draws a cusp there (the chin's spikes in the demo's frames)."""
    pts, nrm, truth = _synthetic_scan(template)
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
        _, _, _, faces, skin = fit_viseme(template, pts, nrm, lms, np.zeros(3), None,
                                          Params(stiffness=FAST.stiffness,
                                                 iterations_per_step=2, icp_iterations=10,
                                                 jaw_patch_share=share))
        kinks[share] = _kinks_mm(skin, truth[ids], faces, jaw)
    alone, patch = kinks[0.0], kinks[Params().jaw_patch_share]
    # median 0.74 mm against 0.11, the worst 1.09 against 0.51
    assert np.median(alone) > 4.0 * np.median(patch), (alone, patch)
    assert patch.max() < 0.75, patch
