"""The face found in a scan that holds more than a face, and the fit run on it: a real head bust
(../shared/data/real-head) with its ears, neck and shoulders, as a scanner sees it, and as a
turntable scans it from every side."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline import InputError, StageContext
from stages import cleanup
from tests import real_head
from visemesh.formats import read_ply, write_ply
from visemesh.geometry.cloud import Params as CleanParams
from visemesh.geometry.cloud import clean
from visemesh.geometry.scans import scanner_position
from visemesh.registration.face_region import MIN_BEYOND, find_face
from visemesh.registration.fit import fit_viseme
from visemesh.registration.generic_face import generic_face
from visemesh.registration.params import Params


def bust_like(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A 'nose' (a 25 mm bump) on a 'face' (a plane 0.5 m in front of the scanner) over a
    'chest' plane reaching further toward the scanner below it. Returns (points, nose tip)."""
    rng = np.random.default_rng(seed)
    face = np.c_[rng.uniform(-0.08, 0.08, (6000, 2)), np.zeros(6000)]
    bump = 0.025 * np.exp(-(face[:, 0] ** 2 + face[:, 1] ** 2) / (2 * 0.012**2))
    face[:, 2] = bump
    chest = np.c_[rng.uniform(-0.25, 0.25, 8000), rng.uniform(-0.45, -0.2, 8000), np.zeros(8000)]
    chest[:, 2] = 0.02 + 0.02 * np.cos(chest[:, 0] * 8)  # rounded, and ahead of the face
    points = np.vstack([face, chest]) + [0.0, 0.0, -0.5]
    return points, np.array([0.0, 0.0, -0.475])


def test_the_nose_tip_is_what_stands_out_not_what_is_nearest():
    points, tip = bust_like()
    region = find_face(points, np.zeros(3), 0.15)
    assert np.linalg.norm(region.nose_tip - tip) < 0.003
    assert region.inside[:6000].all() and not region.inside[6000:].any()  # the chest is out
    report = region.report()
    assert report["points"] == 6000 and report["of"] == 14000 and report["reach_m"] == 0.15


def test_a_face_alone_is_taken_whole():
    """A few points beyond reach (under MIN_BEYOND of the scan) are the scan's own edge: the
    scan is taken whole; more of them are a bust's, and are left out."""
    points, _ = bust_like()
    face = points[:6000]
    rng = np.random.default_rng(1)
    edge = np.c_[rng.uniform(-0.05, 0.05, 400), rng.uniform(-0.25, -0.2, 400), np.full(400, -0.52)]

    def share_inside(n_far: int) -> float:
        return find_face(np.vstack([face, edge[:n_far]]), np.zeros(3), 0.13).inside.mean()

    assert int(MIN_BEYOND * 6000) > 200
    assert share_inside(200) == 1.0
    assert share_inside(400) == 6000 / 6400


def test_the_region_is_deterministic():
    points, _ = bust_like(3)
    a, b = find_face(points, np.zeros(3), 0.15), find_face(points, np.zeros(3), 0.15)
    assert np.array_equal(a.inside, b.inside) and np.array_equal(a.nose_tip, b.nose_tip)


@pytest.fixture(scope="module")
def template():
    return generic_face(1.25, 4.0)


@pytest.mark.shared_data("real-head")
@pytest.mark.parametrize(
    "turn_deg",
    [(0.0, 0.0), (20.0, 0.0), (0.0, 15.0), (0.0, 0.0, 180.0)],
    ids=["frontal", "turned-20", "tipped-15", "y-down"],
)
def test_a_whole_bust_fits_as_it_comes(template, turn_deg):
    """Head, ears, neck and shoulders in view, in any of these poses: the face is found (its
    nose tip within 8 mm of the bust's foremost point: which point of the rounded tip stands
    out furthest depends on the pose), the fit runs on it and is judged on it. Without the
    face region the frontal bust 'diverged' (81 % of the scan farther than 10 mm) and its fit
    sat 23 mm low."""
    scan = real_head.bust_scan(turn_deg)
    points, normals, _ = clean(scan["points"], np.zeros(3), CleanParams())
    full, report, *_ = fit_viseme(
        template, points, normals.astype(float), {}, np.zeros(3), None, Params()
    )
    region = report["face_region"]
    assert region["points"] < 0.8 * region["of"]  # the shoulders left out
    assert np.linalg.norm(np.array(region["nose_tip_m"]) - [0.0, 0.0, -0.5]) < 0.008
    assert report["errors"]["face"]["mean_mm"] < 1.5
    fitted_tip = full[template["landmarks"][30]]
    assert np.linalg.norm(fitted_tip - [0.0, 0.0, -0.5]) < 0.012


def test_what_is_not_a_face_is_still_refused_in_one_line(template):
    rng = np.random.default_rng(2)
    blob = rng.normal(0, 0.03, (6000, 3)) + [0, 0, -0.5]
    normals = np.tile([0.0, 0.0, 1.0], (6000, 1))
    with pytest.raises(InputError, match=r"^the fit diverged .*\[capture\] units.*shows a face$"):
        fit_viseme(template, blob, normals, {}, np.zeros(3), None, Params())


def test_a_stray_point_is_no_nose_tip():
    """An outlier cleanup left in front of the face has too few neighbours to be a tip."""
    points, tip = bust_like()
    stray = np.array([[0.03, 0.02, -0.45]])  # 25 mm in front of the face, alone
    region = find_face(np.vstack([stray, points]), np.zeros(3), 0.15)
    assert np.linalg.norm(region.nose_tip - tip) < 0.003


@pytest.mark.shared_data("real-head")
@pytest.mark.parametrize(
    "turn_deg",
    [(0.0, 0.0), (60.0, 0.0), (0.0, 0.0, 90.0), (170.0, 20.0)],
    ids=["facing-z", "turned-60", "x-up", "turned-170-tipped-20"],
)
def test_a_scan_from_every_side_is_seen_from_the_face(template, turn_deg, tmp_path):
    """A turntable's scan of the whole bust, exported about its own centre (the origin, the
    session's default scanner position, inside it), in any frame: cleanup finds where the nose
    stands out most (its tip within 6 mm of the bust's foremost vertex: which point of the
    rounded tip stands out furthest depends on the direction), keeps what a scanner in front of the face sees,
    and the fit runs on that as on a one-view scan. Before, the capture stage refused such a
    scan ("the scanner position lies inside the scan")."""
    scan = real_head.bust_all_round(turn_deg, n_points=120000)
    write_ply(tmp_path / "raw.ply", scan["points"])
    (tmp_path / "scanner.json").write_text(json.dumps({"position_m": [0.0, 0.0, 0.0]}))
    ctx = StageContext.for_test(
        cleanup.STAGE,
        tmp_path / "out",
        inputs={"raw_scan": tmp_path / "raw.ply", "scanner": tmp_path / "scanner.json"},
    )
    cleanup.STAGE.run(ctx, CleanParams())
    view = json.loads((tmp_path / "out" / "cleanup.json").read_text())["view"]
    assert np.linalg.norm(np.array(view["nose_tip_m"]) - scan["nose_tip"]) < 0.006
    seen = read_ply(tmp_path / "out" / "clean_scan.ply")
    assert len(seen.points) < 0.5 * len(scan["points"])  # the back of the head left out
    position = scanner_position(tmp_path / "out" / "scanner.json")
    assert np.mean(np.sum(seen.normals * (position - seen.points), axis=1) > 0) > 0.99
    full, report, *_ = fit_viseme(
        template,
        seen.points.astype(float),
        seen.normals.astype(float),
        {},
        position,
        None,
        Params(),
    )
    assert report["errors"]["face"]["mean_mm"] < 1.5
    assert np.linalg.norm(full[template["landmarks"][30]] - scan["nose_tip"]) < 0.01


@pytest.mark.shared_data("real-head")
def test_holes_and_spikes_of_stray_points_off_the_hair_are_not_the_nose(template):
    """Six 12 mm holes, and 40 spikes of stray points standing 10-40 mm out of the top of the
    head toward the scanner (as a scanner's mixed pixels at hair leave them, dense enough for
    cleanup to keep): a spike's end stood out further than the nose and the face region was
    centred 96 mm above the nose tip."""
    rng = np.random.default_rng(3)
    points = real_head.bust_scan()["points"]
    for centre in points[rng.choice(len(points), 6)]:
        points = points[np.linalg.norm(points - centre, axis=1) > 0.012]
    top = points[points[:, 1] > np.percentile(points[:, 1], 90)]
    spikes = []
    for base in top[rng.choice(len(top), 40)]:
        direction = np.array([0.0, 0.6, 0.8]) + rng.normal(0, 0.3, 3)
        length = rng.uniform(0.01, 0.04)
        spikes.append(
            base + direction / np.linalg.norm(direction) * rng.uniform(0, length, (40, 1))
        )
    kept, normals, _ = clean(np.vstack([points, *spikes]), np.zeros(3), CleanParams())
    full, report, *_ = fit_viseme(
        template, kept, normals.astype(float), {}, np.zeros(3), None, Params()
    )
    assert np.linalg.norm(np.array(report["face_region"]["nose_tip_m"]) - [0, 0, -0.5]) < 0.008
    assert report["errors"]["face"]["mean_mm"] < 1.5
