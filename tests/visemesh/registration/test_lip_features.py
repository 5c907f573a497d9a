"""lip_profiles and lip_features: the midline profile's lips, meeting line and opening, found on point sets."""

from __future__ import annotations

import numpy as np
import pytest

from visemesh.registration.lip_features import mouth_corners
from visemesh.registration.lip_profiles import (
    ProfileFrame,
    drop_hidden,
    find_features,
    profile_features,
    surface_runs,
)

FRAME = ProfileFrame(np.zeros(3), np.eye(3)[0], np.eye(3)[1], np.eye(3)[2])
PREDICTED = {
    "subnasale": -0.012,
    "upper_lip": -0.022,
    "stomion": -0.030,
    "lower_lip": -0.036,
    "sulcus": -0.048,
    "chin": -0.060,
}


def _bump(y, centre, height, width):
    return height * np.exp(-0.5 * ((y - centre) / width) ** 2)


def face_sheet(
    opening: tuple[float, float] | None,
    seed: int = 0,
    n: int = 40000,
    half_width: float = 0.02,
    mouth_half_width: float = 0.06,
):
    """A face-like sheet seen from the front (depth toward +z): nose, upper lip, a meeting line
    at y = -30 mm (a crease) or an opening between the given heights (teeth 8 mm behind the
    lips), lower lip, sulcus, chin; 0.1 mm noise. The crease and the opening end at
    |x| = mouth_half_width, the opening narrowing to nothing there. Returns (points (n, 3),
    stomion height)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-half_width, half_width, n)
    y = rng.uniform(-0.075, 0.005, n)
    mouth = np.abs(x) < mouth_half_width
    lips = np.clip(1 - (x / mouth_half_width) ** 4, 0, 1)  # the lips end at the corners
    z = (
        _bump(y, 0.0, 0.02, 0.006)
        + lips * _bump(y, -0.024, 0.004, 0.003)
        + lips * _bump(y, -0.036, 0.003, 0.003)
        + _bump(y, -0.060, 0.004, 0.005)
        + 0.2 * (y < -0.065) * (y + 0.065)
    )
    crease = 0.0015 * np.exp(-0.5 * ((y + 0.030) / 0.0006) ** 2)  # the lips' meeting crease
    z = z - crease * mouth
    if opening is not None:
        top, bottom = opening
        narrowing = np.sqrt(np.clip(1 - (x / mouth_half_width) ** 2, 0, 1))
        inside = (
            mouth
            & (y < -0.030 + (top + 0.030) * narrowing)
            & (y > -0.030 + (bottom + 0.030) * narrowing)
        )
        z[inside] -= 0.008
    z = z + rng.normal(0, 1e-4, n)
    return np.c_[x, y, z], -0.030


def test_closed_mouth_gives_the_meeting_line():
    pts, stomion = face_sheet(None)
    found = profile_features(pts, FRAME, PREDICTED, 0.008)
    assert "opening_top" not in found
    assert abs(found["stomion"][1] - stomion) < 0.001
    assert abs(found["upper_lip"][1] - -0.024) < 0.0015
    assert abs(found["lower_lip"][1] - -0.036) < 0.0015


@pytest.mark.parametrize("opening", [(-0.029, -0.034), (-0.029, -0.050)])
def test_open_mouth_gives_the_opening_edges(opening):
    """The opening's edges, also when its bottom is far lower than the template predicts the
    meeting line (a wide-open jaw: 20 mm below)."""
    pts, _ = face_sheet(opening)
    found = profile_features(pts, FRAME, PREDICTED, 0.008)
    assert "stomion" not in found
    assert abs(found["opening_top"][1] - opening[0]) < 0.001
    assert abs(found["opening_bottom"][1] - opening[1]) < 0.001


def test_hidden_bins_are_dropped_but_an_opening_is_kept():
    depth = np.zeros(40)
    depth[10] = -0.01  # one bin that caught only what lies behind
    depth[20:30] = -0.01  # an opening 5 mm tall
    out = drop_hidden(depth)
    assert np.isnan(out[10])
    assert np.isfinite(out[20:30]).all()


def test_no_profile_finds_nothing():
    v = np.arange(0.0, -0.08, -0.0005)
    assert find_features(v, np.full(len(v), np.nan), PREDICTED, 0.008) == {}


@pytest.mark.parametrize("opening", [None, (-0.027, -0.040)])
def test_mouth_corners_are_where_the_lips_line_ends(opening):
    pts, stomion = face_sheet(opening, n=150000, half_width=0.04, mouth_half_width=0.022)
    mid = stomion if opening is None else 0.5 * (opening[0] + opening[1])
    height = 0.0 if opening is None else opening[0] - opening[1]
    corners = mouth_corners(pts, FRAME, mid, height)
    assert corners is not None
    right, left = corners
    assert abs(right[0] + 0.022) < 0.002 and abs(left[0] - 0.022) < 0.002
    assert abs(right[1] - stomion) < 0.0015 and abs(left[1] - stomion) < 0.0015


def test_the_corner_is_not_followed_along_the_cheeks_shallow_fold(monkeypatch):
    """Beyond a closed mouth's corners a shallow fold (0.8 mm deep; the crease between the lips
    1.5 mm, between their bulges) goes on out and down, as a cheek's fold does: the corner is where the lips' deep crease ends. Past
    CREASE_MIN_M alone the line went on down the fold, and the corners came out wide and low
    (2-4 mm on ICT's scans)."""
    import visemesh.registration.lip_features as lf

    pts, stomion = face_sheet(None, n=150000, half_width=0.04, mouth_half_width=0.022)
    ax = np.abs(pts[:, 0])
    fold_y = -0.030 - 0.5 * (ax - 0.021)
    fold = (ax > 0.021) & (ax < 0.036)
    pts[:, 2] -= fold * 0.0008 * np.exp(-0.5 * ((pts[:, 1] - fold_y) / 0.0006) ** 2)
    right, left = mouth_corners(pts, FRAME, stomion)
    assert abs(right[0] + 0.022) < 0.002 and abs(left[0] - 0.022) < 0.002
    monkeypatch.setattr(lf, "CREASE_FRACTION", 0.0)
    right, left = mouth_corners(pts, FRAME, stomion)
    assert min(-right[0], left[0]) > 0.026


def test_no_crease_no_corners():
    rng = np.random.default_rng(3)
    pts = np.c_[rng.uniform(-0.04, 0.04, (60000, 2)), rng.normal(0, 1e-4, 60000)]
    assert mouth_corners(pts, FRAME, -0.03) is None


def test_a_scan_without_a_face_gives_no_landmarks():
    """A flat patch (no lips to find): no landmark, no error; the fit goes on without them."""
    from visemesh.registration.generic_face import generic_face
    from visemesh.registration.lip_features import scan_lip_landmarks, template_features
    from visemesh.registration.regions import skin_submesh

    t = generic_face()
    ids, faces = skin_submesh(t)
    remap = -np.ones(len(t["part"]), np.int64)
    remap[ids] = np.arange(len(ids))
    lm = remap[t["landmarks"]]
    skin = t["vertices"][ids].astype(np.float64)
    feats = template_features(skin, faces, lm, 0.008)
    assert {"upper_lip", "lower_lip"} <= set(feats.vertex[0])
    rng = np.random.default_rng(4)
    flat = np.c_[rng.uniform(-0.08, 0.08, (20000, 2)), rng.normal(0, 1e-4, 20000)]
    got_ids, got_pos, found = scan_lip_landmarks(
        flat, skin, lm, feats, np.array([0.0, 0, 1]), np.array([0.0, 1, 0]), 0.008
    )
    assert len(got_ids) == len(got_pos) == len(found) == 0


@pytest.mark.parametrize("shift", [0.0, 0.004])
def test_the_symmetry_plane_is_found_where_the_start_misses_it(shift):
    """A face 4 mm to the side of where the start puts its midline (a turned head): the
    profile's plane moves there; a face where the start says stays (shifts within 1 mm are the
    face's own asymmetry)."""
    from visemesh.registration.lip_features import symmetry_offset

    pts, _ = face_sheet((-0.028, -0.036), n=200000, half_width=0.05, mouth_half_width=0.022)
    pts[:, 0] += shift
    got = symmetry_offset(pts, FRAME, -0.005, -0.065)
    assert abs(got - shift) <= 0.0005


def test_a_step_behind_the_lip_edge_ends_the_surface_even_across_empty_bins():
    """Thinned scans leave empty bins: the demo's aa had its upper lip's edge and the incisors
    7.5 mm behind it four bins apart. A slope of 2.5 mm per bin over them joined the two into
    one surface (and 62 went onto the teeth); a step of two bins' worth or more does not."""
    lip = -0.4928 + np.arange(6) * -0.0002
    depth = np.r_[lip, [np.nan] * 3, [-0.5003, np.nan, -0.5001, np.nan, -0.5005]]
    runs = surface_runs(depth)
    assert runs[0] == (0, 5) and runs[1][0] == 9
    # a steep surface, sampled every other bin, stays one piece
    steep = -0.49 - np.arange(12) * 0.001
    steep[1::2] = np.nan
    assert surface_runs(steep) == [(0, 10)]


def _template_skin():
    from visemesh.registration.generic_face import generic_face
    from visemesh.registration.regions import skin_submesh

    t = generic_face()
    ids, faces = skin_submesh(t)
    remap = -np.ones(len(t["part"]), np.int64)
    remap[ids] = np.arange(len(ids))
    return t["vertices"][ids].astype(np.float64), faces, remap[t["landmarks"]]


def test_teeth_one_empty_bin_behind_the_upper_lip_are_not_its_surface_on_the_midline():
    """ICT's "E": the upper lip's edge, one empty bin, then the incisors 3.4 mm behind it. Two
    bins' worth of slope let the teeth join the lip (62 went onto the teeth's end, 4 mm too deep
    and 2 mm low); on the midline one bin's worth ends the lip at its edge. Off the midline two
    bins' worth still hold a steep crease's walls together."""
    from visemesh.registration.lip_features import COLUMNS, _jump_bins

    v = np.arange(-0.020, -0.060, -0.0005)
    depth = np.where(v > -0.0325, -0.0005 * ((v + 0.020) / 0.004) ** 2, np.nan)  # the upper lip
    depth[(v < -0.0327) & (v > -0.035)] = -0.0045 - 0.0034  # the teeth
    depth[v < -0.041] = -0.012 + 0.2 * (v[v < -0.041] + 0.041)  # the lower lip
    edge = int(np.flatnonzero(v > -0.0325)[-1])
    assert _jump_bins(COLUMNS[0]) == 1 and _jump_bins(COLUMNS[1]) == _jump_bins(COLUMNS[2]) == 2
    assert surface_runs(depth, jump_bins=1)[0] == (0, edge)
    assert surface_runs(depth, jump_bins=2)[0][1] > edge + 2  # the teeth joined the lip
    predicted = {"subnasale": -0.012, "upper_lip": -0.024, "chin": -0.060}
    found = find_features(v, depth, predicted, 0.008, jump_bins=1)
    assert found["opening_top"][0] == pytest.approx(v[edge])


@pytest.mark.parametrize("open_mouth", [True, False])
def test_a_lip_with_no_border_to_see_takes_its_height_from_the_openings_edge(open_mouth):
    """The lower lip rolled in (ICT's FF: no bulge and hollow below the opening, and its outer
    landmarks went 6-7.5 mm down with the face below): 57 is placed the start's lip height
    below the opening's bottom edge, on the scan. A closed mouth's meeting line is not the
    inner lip's edge (PP's lies 4.7 mm behind it): there no border is placed."""
    from visemesh.registration.lip_features import scan_lip_landmarks, template_features
    from visemesh.registration.lip_profiles import surface_points

    skin, faces, lm = _template_skin()
    feats = template_features(skin, faces, lm, 0.008)
    pts = surface_points(skin, faces, per_m2=6e6, seed=1)
    # the face below the upper lip's edge (-29 mm) a plane sloping back, the template's own
    # opening filled: no lower lip's bulge, no sulcus
    rng = np.random.default_rng(2)
    pts = np.r_[
        pts[pts[:, 1] > -0.029],
        np.c_[
            rng.uniform(-0.04, 0.04, (40000, 1)),
            rng.uniform(-0.080, -0.029, (40000, 1)),
            np.zeros((40000, 1)),
        ],
    ]
    lower = pts[:, 1] <= -0.029
    pts[lower, 2] = 0.0056 + 0.25 * (pts[lower, 1] + 0.029)
    if open_mouth:  # an opening below the upper lip, 35 mm wide
        pts = pts[~((pts[:, 1] < -0.031) & (pts[:, 1] > -0.035) & (np.abs(pts[:, 0]) < 0.0175))]
    else:  # the lips meet in a crease 1 mm deep
        pts[lower, 2] -= 0.001 * np.exp(-0.5 * ((pts[lower, 1] + 0.0305) / 0.0005) ** 2)
    ids, pos, found = scan_lip_landmarks(
        pts, skin, lm, feats, np.array([0.0, 0, 1]), np.array([0.0, 1, 0]), 0.008
    )
    assert "lower_lip_0" not in found
    if not open_mouth:
        assert found["ibug_66"][1] == pytest.approx(-0.0305, abs=0.001)  # the meeting line
        assert "ibug_57" not in found
        return
    bottom = found["ibug_66"]
    assert bottom[1] == pytest.approx(-0.035, abs=0.001)
    lip_height = skin[lm[57], 1] - skin[lm[66], 1]
    assert found["ibug_57"][1] == pytest.approx(bottom[1] + lip_height, abs=1e-6)
    assert found["ibug_57"][2] == pytest.approx(
        0.0056 + 0.25 * (found["ibug_57"][1] + 0.029), abs=0.0005
    )


def test_a_lone_bin_in_front_of_the_surface_is_dropped_and_the_surface_kept():
    """An outlier the cleanup left, 2.7 mm in front of the upper lip (ICT's FF, another noise
    draw), cut the lip in two and made an "opening" 3 mm above the lips' own (66 went 17 mm
    off). A bin between two that lie far behind (seen through a gap) is surface, not a spike."""
    v = np.arange(0.0, -0.020, -0.0005)
    lip = -0.002 * np.sin(np.linspace(0, np.pi, len(v)))
    spiked = lip.copy()
    spiked[15] += 0.0027
    out = drop_hidden(spiked)
    assert np.isnan(out[15]) and np.isfinite(np.delete(out, 15)).all()
    assert surface_runs(out) == [(0, len(v) - 1)]
    assert len(surface_runs(spiked)) == 3  # what the spike did
    between = lip.copy()
    between[[14, 16]] -= 0.02  # behind: dropped, the bin between kept
    out = drop_hidden(between)
    assert np.isnan(out[[14, 16]]).all() and np.isfinite(out[15])


def test_an_opening_with_no_height_is_followed_as_a_crease():
    """ICT's FF: the lower lip tucked a step behind the upper one, 1 mm apart on the midline.
    As an opening, its line ran on past the corners along a cheek's shallow fold (2.5 mm too
    wide each side); as a crease it ends where the lips' crease does."""
    from visemesh.registration.lip_features import found_corners

    pts, stomion = face_sheet(None, n=150000, half_width=0.04, mouth_half_width=0.022)
    ax = np.abs(pts[:, 0])
    fold_y = -0.030 - 0.5 * (ax - 0.021)
    fold = (ax > 0.021) & (ax < 0.036)
    pts[:, 2] -= fold * 0.0008 * np.exp(-0.5 * ((pts[:, 1] - fold_y) / 0.0006) ** 2)
    right, left = found_corners(
        pts, FRAME, {"opening_top": stomion + 0.0005, "opening_bottom": stomion - 0.0005}
    )
    assert abs(right[0] + 0.022) < 0.002 and abs(left[0] - 0.022) < 0.002
