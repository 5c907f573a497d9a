"""The head's own frame (right, up, forward) from a fitted mesh's landmarks."""

from __future__ import annotations

import numpy as np

from visemesh.formats import Points

# a head whose forward or up is further than this from the convention's +z, +y is filmed in
# its own frame (a depth camera's scans: +y down, the face toward -z): render's camera and
# export's root node then turn to the head's own
OWN_FRAME_DEG = 30.0


def head_frame(vertices: Points, landmarks: np.ndarray | None) -> np.ndarray | None:
    """(3, 3) rows: the head's right (eye corner 36 to 45), up (chin 8 to the eyes' middle,
    made square to right) and forward, from a fitted mesh's iBUG landmark vertices; None where
    the template lacks those landmarks, or where the head keeps the convention (within
    OWN_FRAME_DEG of +x, +y, +z: the camera then stays as it always was)."""
    if landmarks is None or len(landmarks) < 48 or min(landmarks[[8, 36, 45]]) < 0:
        return None
    v = np.asarray(vertices, np.float64)
    eyes = [i for i in range(36, 48) if landmarks[i] >= 0]
    right = v[landmarks[45]] - v[landmarks[36]]
    right /= np.linalg.norm(right)
    up = v[landmarks[eyes]].mean(axis=0) - v[landmarks[8]]
    up -= (up @ right) * right
    up /= np.linalg.norm(up)
    axes = np.stack([right, up, np.cross(right, up)])
    limit = np.cos(np.radians(OWN_FRAME_DEG))
    return None if axes[1, 1] > limit and axes[2, 2] > limit else axes
