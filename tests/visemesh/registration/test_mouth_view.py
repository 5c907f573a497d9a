"""registration.mouth_view: what shows through the mouth's opening, what lies in front."""

from __future__ import annotations

import numpy as np

from visemesh.registration.mouth_view import mouth_interior_points


def test_mouth_interior_points_are_those_seen_through_the_opening():
    # an elliptic inner-lip loop 30 x 10 mm at z = 0, looking along +z
    a = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    loop = np.stack([0.015 * np.cos(a), 0.005 * np.sin(a), np.zeros_like(a)], axis=1)
    pts = np.array(
        [
            [0.0, 0.0, -0.006],  # teeth behind the opening
            [0.0, 0.001, 0.0005],  # level with the lips, well inside the loop
            [0.0, 0.0049, 0.0],  # on the lip's edge: lip, not mouth
            [0.0, 0.009, -0.006],
        ]
    )  # outside the loop (behind the upper lip)
    got = mouth_interior_points(pts, loop, np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]))
    assert got.tolist() == [True, True, False, False]
