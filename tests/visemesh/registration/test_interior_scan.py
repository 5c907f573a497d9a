"""interior_scan: a rigid part's shift from what the scanner saw past it (`visibility_shift`)."""

from __future__ import annotations

import numpy as np

from visemesh.registration.interior_scan import UPPER_HEIGHT_COST, visibility_shift


def _plate(y, z0, z1, half_x=0.01):
    """A horizontal square (two triangles) at height y from depth z0 to z1, metres."""
    v = np.array([[-half_x, y, z0], [half_x, y, z0], [half_x, y, z1], [-half_x, y, z1]])
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def _grid_points(y, z0, z1, n=12, half_x=0.008):
    x, z = np.meshgrid(np.linspace(-half_x, half_x, n), np.linspace(z0, z1, n))
    return np.c_[x.ravel(), np.full(x.size, y), z.ravel()]


def _visibility(part_v, part_f, skin_v, skin_f, pts, height_cost=1.0):
    vertices = np.r_[part_v, skin_v]
    skin_f = skin_f + len(part_v)
    centre = np.zeros(3)
    mouth = np.array([0.0, -0.06, -0.5])
    axis = (centre - mouth) / np.linalg.norm(centre - mouth)
    up = np.array([0.0, 1.0, 0.0])
    up = up - (up @ axis) * axis
    up /= np.linalg.norm(up)
    return visibility_shift(
        vertices,
        part_f,
        skin_f,
        pts,
        axis,
        up,
        np.array([0.0, 1.0, 0.0]),
        np.array([0.0, 0.0, 1.0]),
        centre,
        float(np.linalg.norm(mouth)),
        height_cost=height_cost,
    )


def test_visibility_moves_a_part_out_of_the_rays_the_scanner_saw_past_it():
    """A generic tongue 6 mm higher than the person's: the scanner, above the face, saw the
    person's tongue through where the generic one stands. Nearest-point matching would pull it
    to the back wall as much as to the tongue; the rays move it down to the one it saw."""
    tongue_v, tongue_f = _plate(-0.065, -0.53, -0.51)
    far_v, far_f = _plate(-0.2, -0.30, -0.29)  # skin far from the mouth: no constraint
    wall_x, wall_y = np.meshgrid(np.linspace(-0.008, 0.008, 9), np.linspace(-0.072, -0.066, 7))
    pts = np.r_[
        _grid_points(-0.071, -0.528, -0.512),  # the person's tongue
        np.c_[wall_x.ravel(), wall_y.ravel(), np.full(wall_x.size, -0.56)],
    ]  # back
    shift, report = _visibility(tongue_v, tongue_f, far_v, far_f, pts)
    assert report["rays_through_before"] > 20
    assert report["rays_through"] < report["rays_through_before"] / 5
    assert report["seen"] > report["seen_before"]
    assert abs(shift[1] + 0.006) <= 0.0011 and abs(shift[2]) <= 0.0011 and shift[0] == 0


def test_rays_past_the_upper_rows_edge_move_it_back_not_up():
    """The scanner, above the face, saw the back of the mouth past the lowest millimetre of an
    upper row (a plate facing it) that stands too far forward: the rays say the row is not
    there, and either raising it 1 mm or moving it back clears them. The row's height under
    the lip is the better known of the two (the demo's scan-driven steps moved its depth by
    0.6-2.7 mm and left its height within 0.2 mm of the truth; oh's row, raised 1 mm by its
    rays, showed the cavity where the person's teeth were), so its height costs UPPER_HEIGHT_COST
    times as much: it goes back. Any other part still goes the shorter way, up."""
    row_v = np.array(
        [
            [-0.01, -0.071, -0.52],
            [0.01, -0.071, -0.52],
            [0.01, -0.063, -0.52],
            [-0.01, -0.063, -0.52],
        ]
    )
    row_f = np.array([[0, 1, 2], [0, 2, 3]])
    far = _plate(-0.2, -0.30, -0.29)
    x, y = np.meshgrid(np.linspace(-0.007, 0.007, 8), np.linspace(-0.0709, -0.0706, 3))
    # a wall 40 mm further back, on the rays through the row's lowest 0.4 mm
    wall = np.c_[x.ravel(), y.ravel(), np.full(x.size, -0.52)] * (0.56 / 0.52)
    shift, report = _visibility(row_v, row_f, *far, wall, height_cost=UPPER_HEIGHT_COST)
    assert report["rays_through_before"] >= 20 and report["rays_through"] == 0
    assert shift[1] == 0.0 and -0.008 < shift[2] < 0.0
    shift, report = _visibility(row_v, row_f, *far, wall)
    assert report["rays_through"] == 0 and shift[1] > 0.0 and shift[2] == 0.0


def test_a_few_points_do_not_draw_a_part_away():
    """A row (a plate facing the scanner) that no ray passes through; 8 mm below it the
    scanner saw a surface. Four points there are no sighting (the row stays; three stray points
    drew the demo aa's lower teeth 10 mm back); sixteen are (it goes down to them)."""
    part_v = np.array(
        [
            [-0.01, -0.071, -0.52],
            [0.01, -0.071, -0.52],
            [0.01, -0.065, -0.52],
            [-0.01, -0.065, -0.52],
        ]
    )
    part_f = np.array([[0, 1, 2], [0, 2, 3]])
    far = _plate(-0.2, -0.30, -0.29)

    def below(n):
        x, y = np.meshgrid(np.linspace(-0.008, 0.008, n), np.linspace(-0.0785, -0.0735, n))
        return np.c_[x.ravel(), y.ravel(), np.full(x.size, -0.52)]

    back = _grid_points(-0.095, -0.60, -0.59, n=3, half_x=0.004)  # far off: no sighting
    stays, report = _visibility(part_v, part_f, *far, np.r_[below(2), back])
    assert report["rays_through"] == 0 and np.allclose(stays, 0.0)
    goes, report = _visibility(part_v, part_f, *far, np.r_[below(4), back])
    assert report["seen"] >= 10 and abs(goes[1] + 0.008) <= 0.0015


def test_visibility_never_brings_a_part_out_in_front_of_the_skin():
    """The scan asks for the part 8 mm forward; the lip 3 mm in front of it stops it there."""
    tongue_v, tongue_f = _plate(-0.07, -0.53, -0.51)
    pts = _grid_points(-0.07, -0.522, -0.502)
    free, _ = _visibility(tongue_v, tongue_f, *_plate(-0.2, -0.30, -0.29), pts)
    assert abs(free[2] - 0.008) <= 0.0011
    lip_v = np.array(
        [
            [-0.02, -0.09, -0.507],
            [0.02, -0.09, -0.507],
            [0.02, -0.05, -0.507],
            [-0.02, -0.05, -0.507],
        ]
    )
    held, _ = _visibility(tongue_v, tongue_f, lip_v, np.array([[0, 1, 2], [0, 2, 3]]), pts)
    assert held[2] <= 0.003 + 1e-9
    moved = tongue_v + held
    assert moved[:, 2].max() <= -0.507
