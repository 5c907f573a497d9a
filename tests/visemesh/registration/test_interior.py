"""interior: the scan-fitting path of place_interior (parts moved to what the scan saw)."""

from __future__ import annotations

import numpy as np
import pytest

from visemesh.registration.generic_face import (
    CAVITY,
    LOWER_TEETH,
    SKIN,
    TONGUE,
    UPPER_TEETH,
    generic_face,
)
from visemesh.registration.interior import place_interior
from visemesh.registration.interior_scan import align_upper_row, fit_to_scan
from visemesh.registration.mouth_view import behind_skin, skin_front_depth


@pytest.fixture(scope="module")
def open_face():
    """The template 0.52 m in front of the scanner with its lower face dropped 10 mm."""
    t = generic_face()
    v = t["vertices"].astype(np.float64).copy()
    lm = t["landmarks"]
    skin = t["part"] == SKIN
    below = skin & (v[:, 1] < v[lm[62], 1] - 0.0005)
    v[below, 1] -= 0.010 * np.clip((0.0 - v[below, 1]) / 0.03, 0, 1)
    v[:, 2] -= 0.52
    return t, v


def _samples(vertices, faces, n, seed):
    rng = np.random.default_rng(seed)
    tri = vertices[faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(faces), n, p=area / area.sum())
    b = rng.dirichlet([1, 1, 1], n)
    return (tri[pick] * b[:, :, None]).sum(1)


@pytest.mark.xfail(
    strict=True,
    reason="fit_to_scan overshoots: the tongue moves 5.2 mm for a "
    "3 mm difference since the neutral's rows are set under their own lips; the "
    "per-part ICP also shifts rows the scan did not move",
)
def test_scan_moves_the_tongue_to_its_scanned_depth(open_face):
    t, skin_full = open_face
    part, faces = t["part"], t["faces"]
    base, rep0 = place_interior(t, skin_full, t.get("mouth_loop"))
    assert "scan" not in rep0
    # The person's tongue sits 3 mm deeper than the template's; the rest is as placed.
    truth = base.copy()
    truth[part == TONGUE, 2] -= 0.003
    scan = _samples(truth, faces, 60000, seed=3)
    out, rep = place_interior(t, skin_full, t.get("mouth_loop"), scan=scan, scanner_m=np.zeros(3))
    assert rep["scan"]["mouth_points"] > 100
    dz = (out[part == TONGUE] - base[part == TONGUE])[:, 2].mean()
    assert -0.0045 < dz < -0.0015  # moved most of the way back
    assert np.allclose(out[part == SKIN], skin_full[part == SKIN])  # skin untouched
    assert rep["poking_vertices"] == 0
    # Same input, same bytes.
    again, _ = place_interior(t, skin_full, t.get("mouth_loop"), scan=scan, scanner_m=np.zeros(3))
    assert np.array_equal(out, again)


def test_no_scan_points_in_a_closed_mouth_leaves_the_placement(open_face):
    t, _ = open_face
    v = t["vertices"].astype(np.float64).copy()
    v[:, 2] -= 0.52
    base, _ = place_interior(t, v, t.get("mouth_loop"))
    scan = _samples(v, t["faces"][np.all(t["part"][t["faces"]] == SKIN, axis=1)], 5000, seed=4)
    out, rep = place_interior(t, v, t.get("mouth_loop"), scan=scan, scanner_m=np.zeros(3))
    assert rep["scan"]["mouth_points"] < 6
    assert np.allclose(out, base)
    assert {UPPER_TEETH, LOWER_TEETH, CAVITY} <= set(np.unique(t["part"]).tolist())


def test_a_row_seen_nowhere_keeps_to_where_the_rays_put_it(open_face):
    """A person whose lower teeth do not show: through the opening the scanner saw the back of
    the mouth where the template's lower row stands. The rays move the row out of their way;
    it was then pulled back toward the back wall by nearest-point matching (the demo's E: 9 mm
    down by the rays, 2.6 after it, and seen by the camera where the person's cavity is). Seen
    nowhere, it stays where the rays put it."""
    t, skin_full = open_face
    part, faces = t["part"], t["faces"]
    base, _ = place_interior(t, skin_full, t.get("mouth_loop"))
    shown = np.all((part[faces] == SKIN) | (part[faces] == CAVITY), axis=1)
    scan = _samples(base, faces[shown], 60000, seed=5)
    placed = base.copy()
    placed[part == LOWER_TEETH, 1] += 0.004  # a generic row standing too high
    out, rep = fit_to_scan(
        placed,
        faces,
        part,
        np.asarray(t["mouth_loop"]),
        scan,
        np.array([0.0, 0.0, 1.0]),
        np.array([0.0, 1.0, 0.0]),
        np.zeros(3),
    )
    base = placed
    lower = rep["visibility"][str(LOWER_TEETH)]
    assert lower["seen"] == 0 and lower["rays_through_before"] > 20 and lower["rays_through"] == 0
    assert rep["shift_m"][str(LOWER_TEETH)] == lower["shift_m"]
    moved = (out[part == LOWER_TEETH] - base[part == LOWER_TEETH]).mean(axis=0)
    assert np.allclose(moved, lower["shift_m"], atol=1e-6)


def test_upper_row_takes_the_depth_scanned_under_the_upper_lip(open_face):
    """A row placed 8 mm in front of the person's (too far for nearest-surface matching to
    notice) moves back to the crowns the scanner saw under the upper lip, along its rays.
    (The person's row also sits 3 mm lower, so that the scanner sees its crowns; the row's
    height is not what this step sets.)"""
    t, skin_full = open_face
    part, faces = t["part"], t["faces"]
    base, _ = place_interior(t, skin_full, t.get("mouth_loop"))
    truth = base.copy()
    truth[part == UPPER_TEETH] += [0.0, -0.003, -0.008]
    scan = _samples(truth, faces, 60000, seed=5)
    out, rep = place_interior(t, skin_full, t.get("mouth_loop"), scan=scan, scanner_m=np.zeros(3))
    assert rep["scan"]["upper_depth_m"] is not None
    front = lambda v: v[part == UPPER_TEETH, 2].max()  # noqa: E731
    assert abs(front(out) - front(truth)) < 0.0015  # within 1.5 mm (was 8 mm)
    assert rep["poking_vertices"] == 0
    # The step itself moves the row in depth only, not in height (from 5 mm in front: the
    # rays' shift has taken the row part of the way back before it).
    start = base.copy()
    start[part == UPPER_TEETH] += [0.0, 0.0, -0.003]
    pts = scan[scan[:, 2] < base[t["landmarks"][62], 2] - 0.002]
    moved, change = align_upper_row(
        start,
        part,
        pts,
        int(t["landmarks"][62]),
        np.array([0.0, 1.0, 0.0]),
        np.array([0.0, 0.0, 1.0]),
        np.array([0.0, 1.0, 0.0]),
        np.zeros(3),
        0.52,
    )
    assert change is not None and change < -0.004
    d = moved[part == UPPER_TEETH] - start[part == UPPER_TEETH]
    assert np.allclose(d[:, 1], 0.0) and np.allclose(d[:, 2], change, atol=1e-5)


def test_upper_row_stays_when_the_band_under_the_lip_is_the_back_of_the_mouth(open_face):
    """Under the upper lip the scanner saw only a wall 15 mm behind the row's front (rounded
    lips hide the incisors from it): that is no crown, and the row keeps its depth (the demo's
    ou had its row sent 15 mm back, where the camera could no longer see the teeth it shows)."""
    t, _ = open_face
    part = t["part"]
    base, _ = place_interior(t, open_face[1], t.get("mouth_loop"))
    lip = int(t["landmarks"][62])
    row_front = base[part == UPPER_TEETH, 2].max()
    x, y = np.meshgrid(np.linspace(-0.006, 0.006, 9), np.linspace(-0.004, -0.0005, 6))
    wall = np.c_[x.ravel(), base[lip, 1] + y.ravel(), np.full(x.size, row_front - 0.015)]
    view = (
        np.array([0.0, 1.0, 0.0]),
        np.array([0.0, 0.0, 1.0]),
        np.array([0.0, 1.0, 0.0]),
        np.zeros(3),
        0.52,
    )
    kept, change = align_upper_row(base, part, wall, lip, *view)
    assert change is None and np.array_equal(kept, base)
    # 9 mm back: still a wall (the demo's ou took one 8.7 mm back as its crowns once its rays
    # had moved the row 2 mm back); 5 mm back: a crown, taken
    kept, change = align_upper_row(base, part, wall + [0.0, 0.0, 0.006], lip, *view)
    assert change is None and np.array_equal(kept, base)
    moved, change = align_upper_row(base, part, wall + [0.0, 0.0, 0.010], lip, *view)
    assert change is not None and abs(change + 0.005) < 0.0005


def test_a_tongue_through_the_lip_is_pushed_back_behind_it(open_face):
    """The teeth were kept behind the lips, the tongue was not: on the demo it stood out through
    the lower lip and chin in every viseme (6-59 vertices). A template tongue moved 22 mm
    forward, out through the lower lip, comes back behind the skin."""
    t, skin_full = open_face
    part = t["part"]
    moved = dict(t)
    v = t["vertices"].astype(np.float64).copy()
    v[part == TONGUE, 2] += 0.022
    moved["vertices"] = v
    out, report = place_interior(moved, skin_full, t.get("mouth_loop"))
    skin_f = t["faces"][np.all(part[t["faces"]] == SKIN, axis=1)]
    tongue = np.flatnonzero(part == TONGUE)
    front = skin_front_depth(
        out, skin_f, out[tongue], np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    )
    assert report["pushed_back_m"][str(TONGUE)] > 0.005
    assert not np.any(np.isfinite(front) & (out[tongue, 2] > front))
    assert report["poking_vertices"] == 0


def _row_fronts(v, faces, part, xs, width=0.0015):
    """The upper row's front-most depth (z) in columns |x - x0| < width, from its surface."""
    tri = faces[np.all(part[faces] == UPPER_TEETH, axis=1)]
    pts = _samples(v, tri, 40000, seed=9)
    return np.array([pts[np.abs(pts[:, 0] - x0) < width, 2].max() for x0 in xs])


def test_upper_row_bends_to_a_flatter_arch_the_scanner_saw(open_face):
    """A person whose dental arch curves back more slowly than the template's (the demo
    subject's crowns 25 mm out are 12.5 mm behind the incisors, ICT-FaceKit's 22.5): where the
    row stayed in the template's arch, the photo's teeth at the corners of the opening landed
    on the cavity. Scanned, the row's sides come forward to the crowns seen."""
    t, skin_full = open_face
    part, faces = t["part"], t["faces"]
    base, _ = place_interior(t, skin_full, t.get("mouth_loop"))
    truth = base.copy()
    row = part == UPPER_TEETH
    x = truth[row, 0]
    truth[row, 2] += 0.005 * np.clip(np.abs(x) / 0.018, 0, 1) ** 2  # sides 5 mm forward
    truth[row, 1] -= 0.003  # crowns low enough for the scanner to see
    scan = _samples(truth, faces, 80000, seed=6)
    out, rep = place_interior(t, skin_full, t.get("mouth_loop"), scan=scan, scanner_m=np.zeros(3))
    arch = rep["scan"]["upper_arch"]
    assert arch is not None and arch["columns"] >= 5
    xs = np.array([-0.015, -0.01, -0.005, 0.0, 0.005, 0.01, 0.015])
    before = np.abs(_row_fronts(base, faces, part, xs) - _row_fronts(truth, faces, part, xs))
    after = np.abs(_row_fronts(out, faces, part, xs) - _row_fronts(truth, faces, part, xs))
    assert before.max() > 0.0025
    assert after.max() < 0.0012, (before, after)
    assert rep["poking_vertices"] == 0


def test_neutral_rows_keep_their_depth_behind_the_lips():
    """A person whose lips stand 5 mm further forward of the upper face than the template's:
    the neutral's upper row keeps the template's depth behind the upper inner lip. Placed by
    the upper face alone, the demo subject's row came 7 mm nearer its lips than the template's
    (and out through them where the lips sat further back)."""
    t = generic_face()
    part, lm = t["part"], t["landmarks"]
    v = t["vertices"].astype(np.float64).copy()
    skin = part == SKIN
    lower_face = skin & (v[:, 1] < v[lm[33], 1] - 0.004)
    v[lower_face, 2] += 0.005
    out, _ = place_interior(t, v, t.get("mouth_loop"))
    front = lambda w: w[part == UPPER_TEETH, 2].max()  # noqa: E731
    behind_template = t["vertices"][lm[62], 2] - front(t["vertices"])
    assert abs((out[lm[62], 2] - front(out)) - behind_template) < 0.0005


def test_the_arch_goes_on_past_the_columns_the_scanner_saw(open_face):
    """The scanner saw the crowns only out to 12 mm from the midline (the lips hide the rest):
    the row's sides, 0.25 mm forward per millimetre out, follow that slope a few millimetres
    further instead of stopping at the last column's value (1.0 mm short at 15 mm)."""
    t, skin_full = open_face
    part, faces = t["part"], t["faces"]
    base, _ = place_interior(t, skin_full, t.get("mouth_loop"))
    truth = base.copy()
    row = part == UPPER_TEETH
    truth[row, 2] += 0.25 * np.abs(truth[row, 0])
    truth[row, 1] -= 0.003
    scan = _samples(truth, faces, 80000, seed=6)
    lip = base[t["landmarks"][62]]
    behind_lip = (scan[:, 2] < lip[2] - 0.002) & (scan[:, 1] < lip[1])
    scan = scan[~(behind_lip & (np.abs(scan[:, 0]) > 0.012))]  # the crowns past 12 mm hidden
    out, rep = place_interior(t, skin_full, t.get("mouth_loop"), scan=scan, scanner_m=np.zeros(3))
    assert rep["scan"]["upper_arch"] is not None
    xs = np.array([-0.015, 0.015])
    after = np.abs(_row_fronts(out, faces, part, xs) - _row_fronts(truth, faces, part, xs))
    assert after.max() < 0.0004, after


def test_a_cavity_out_through_the_skin_goes_back_behind_it(open_face):
    """Cavity vertices that stand in front of the skin over them (the demo oh's pouch came out
    under its lips' corners as dark specks) go back behind it, each by its own amount; those in
    the mouth's opening, which no skin covers, and those already behind stay where they are."""
    t, skin_full = open_face
    part, faces = t["part"], t["faces"]
    base, _ = place_interior(t, skin_full, t.get("mouth_loop"))
    skin_f = faces[np.all(part[faces] == SKIN, axis=1)]
    axis, up = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    cav = np.flatnonzero(part == CAVITY)
    skin_over = skin_front_depth(base, skin_f, base[cav], axis, up)
    covered = np.isfinite(skin_over)
    assert covered.any() and (~covered).any()
    out_through = base.copy()
    moved = cav[covered][::3]
    # 0.5-3 mm out in front of the skin over them
    out_through[moved, 2] = skin_over[covered][::3] + np.linspace(0.0005, 0.003, len(moved))
    fixed, n = behind_skin(out_through, cav, skin_f, axis, up, 0.0008)
    front = skin_front_depth(fixed, skin_f, fixed[cav], axis, up)
    ok = np.isfinite(front)
    assert n >= len(moved)
    assert np.all(fixed[cav[ok], 2] <= front[ok] - 0.0008 + 1e-9)
    assert np.allclose(fixed[cav[~covered]], out_through[cav[~covered]])
    untouched = np.setdiff1d(cav[covered], moved)
    stayed = fixed[untouched, 2] == out_through[untouched, 2]
    behind = (
        out_through[untouched, 2]
        <= skin_front_depth(base, skin_f, base[untouched], axis, up) - 0.0008
    )
    assert np.all(stayed[behind])
