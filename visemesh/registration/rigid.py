"""Rigid starts of a fit: where the template's skin begins on a scan.

A similarity (Umeyama 1991) from given landmarks, or from the scanner's viewing direction and
the nose tip, the head possibly tipped, leaned or turned (`tilted_start`), refined by trimmed
similarity ICP (`similarity_icp`); and the head's axes carried by the upper face's rotation
(`upper_face_axes`: the template's +z and +y through a Umeyama fit of its upper face onto a
fit's, not the landmark-built frame of `visemesh.geometry.head_frame`).
"""

from __future__ import annotations

import numpy as np

from visemesh.formats import Points
from visemesh.geometry.mesh import umeyama
from visemesh.registration.regions import STABLE_LANDMARKS, TEMPLATE_AXES


def upper_face_axes(
    template_skin: Points, fitted_skin: Points, upper: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(forward, up) unit (3,): the template's +z and +y carried by the rotation that takes its
    upper face (`upper` (n,) bool) onto the fitted one."""
    _, rot, _ = umeyama(template_skin[upper], fitted_skin[upper], True)
    return rot @ TEMPLATE_AXES[0], rot @ TEMPLATE_AXES[1]


def apply_similarity(s: float, rot: np.ndarray, t: np.ndarray, x: Points) -> Points:
    """x (k, 3) moved by the similarity (s, R, t): s R x + t."""
    return s * x @ rot.T + t


def similarity_icp(
    src: Points,
    target: Points,
    with_scale: bool,
    iterations: int,
    s: float = 1.0,
    rot: np.ndarray | None = None,
    t: np.ndarray | None = None,
    trim: float = 0.8,
    tree=None,
):
    """Trimmed ICP for a similarity transform: src (k, 3) onto target points (n, 3).

    Each iteration keeps the `trim` fraction of closest pairs (robust to the parts of the scan
    the template does not cover and to outliers). tree: target's cKDTree, if one is built.
    Returns (s, R, t).
    """
    from scipy.spatial import cKDTree

    rot = np.eye(3) if rot is None else rot
    t = np.zeros(3) if t is None else t
    tree = cKDTree(target) if tree is None else tree
    for _ in range(iterations):
        moved = apply_similarity(s, rot, t, src)
        d, idx = tree.query(moved)
        keep = d <= np.quantile(d, trim)
        s, rot, t = umeyama(src[keep], target[idx[keep]], with_scale)
    return s, rot, t


def tilt(pitch_deg: float, roll_deg: float) -> np.ndarray:
    """(3, 3) rotation in the template's frame: the head tipped back (+ pitch, about +x), then
    leaned toward its left shoulder (+ roll, about +z, the way it looks), degrees."""
    p, r = np.radians(pitch_deg), np.radians(roll_deg)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(p), -np.sin(p)], [0.0, np.sin(p), np.cos(p)]])
    rz = np.array([[np.cos(r), -np.sin(r), 0.0], [np.sin(r), np.cos(r), 0.0], [0.0, 0.0, 1.0]])
    return rz @ rx


# Head tilts (pitch, roll; degrees) tried as the start of a fit without landmarks: from the
# frontal start alone ICP lost a head tipped 10 degrees back (ICT's neutral: its nose 20 mm
# off, lip landmarks 22 mm) and 20 forward (69 mm), and left one leaned 10-15 degrees to a
# shoulder turned part of the way (subnasale 7-8 mm off, lips 7-10 mm). A head turned sideways
# it follows to 25 degrees; starts turned sideways lost it instead (the trimmed distance
# preferred a face half on the cheek), and so did starts leaned 20 degrees (a head turned 25
# degrees diverged from them), so neither is tried. A quarter and a half turn: a scan whose up
# is not +y (a depth camera's frame, +y down and the face at +z; one with +x up), which
# diverged.
START_TILTS_DEG = (
    (0.0, 0.0),
    (-20.0, 0.0),
    (-10.0, 0.0),
    (10.0, 0.0),
    (20.0, 0.0),
    (0.0, -10.0),
    (0.0, 10.0),
    (0.0, 90.0),
    (0.0, -90.0),
    (0.0, 180.0),
)


START_ICP_ITERATIONS = 15  # each start's rigid ICP, scored
START_VERTICES = 600  # ... on about this many of the skin's vertices
START_MARGIN = 0.05  # a tilted start is taken where it fits this much closer
TURN_MARGIN = 0.12  # ... and a quarter or half turn where it fits this much closer than the
# best upright start: the studio's subject, cut to its face, fitted upside down 6 % closer
# than upright (and was taken so, its mouth where its brows are); the +y-down and +x-up
# scans of ICT and the real bust fit 17-37 % closer turned


def nose_tip_along(scan: Points, forward: np.ndarray) -> np.ndarray:
    """Where a face looking along `forward` (3,) unit has its nose tip on the scan: the mean of
    the points furthest along it among those within 40 mm of the line through the cloud's
    middle along it."""
    centre = np.median(scan, axis=0)
    near = np.linalg.norm(np.cross(scan - centre, forward), axis=1) < 0.04
    if not near.any():
        near[:] = True
    depth = (scan - centre) @ forward
    return scan[near][np.argsort(depth[near])[-max(5, near.sum() // 500) :]].mean(axis=0)


def initial_alignment(
    template_skin: Points,
    tmpl_landmarks: np.ndarray,
    scan: Points,
    scan_landmarks: dict[int, np.ndarray],
    scanner_m: np.ndarray,
    upper: np.ndarray,
    icp_iterations: int,
):
    """Similarity from the template's frame to the scan's (neutral viseme).

    Returns (s, R, t, how) with how naming the method used.
    """
    from scipy.spatial import cKDTree

    tree = cKDTree(scan)
    stable = [i for i in STABLE_LANDMARKS if i in scan_landmarks and tmpl_landmarks[i] >= 0]
    if len(stable) >= 4:
        src = template_skin[tmpl_landmarks[stable]]
        dst = np.array([scan_landmarks[i] for i in stable])
        s, rot, t = umeyama(src, dst, True)
        how = f"landmarks ({len(stable)} stable)"
    else:
        # Face toward the scanner: the template looks along +z with +y up; turn +z toward the
        # scanner and keep the scan's up close to +y; the nose tip on the scan's.
        centre = np.median(scan, axis=0)
        view = scanner_m - centre
        view /= np.linalg.norm(view)
        # up: the scan's +y (+z where the scanner looks along y), square to the view
        guess = np.array([0.0, 1.0, 0.0] if abs(view[1]) < 0.9 else [0.0, 0.0, 1.0])
        y = guess - (guess @ view) * view
        y /= np.linalg.norm(y)
        rot, angles = tilted_start(
            template_skin,
            tmpl_landmarks[30],
            scan,
            tree,
            np.column_stack([np.cross(y, view), y, view]),
        )
        s = 1.0
        t = nose_tip_along(scan, rot[:, 2]) - rot @ template_skin[tmpl_landmarks[30]]
        how = "scanner direction + nose tip"
        if abs(angles[1]) >= 90:
            how += f", turned {angles[1]:+.0f} deg about the view (the scan's up is not its +y)"
        elif any(angles):
            how += f", tilted {angles[0]:+.0f} deg back, {angles[1]:+.0f} sideways"
    s, rot, t = similarity_icp(
        template_skin[upper], scan, True, icp_iterations, s, rot, t, tree=tree
    )
    return s, rot, t, how + " + ICP"


def tilted_start(
    template_skin: Points, tip_vertex: int, scan: Points, tree, facing: np.ndarray
) -> tuple[np.ndarray, tuple[float, float]]:
    """The start's rotation and its tilt (pitch, roll; degrees): `facing` (the template turned
    toward the scanner), or that tilted by one of START_TILTS_DEG where the skin, its nose tip
    on the scan's as the tilt would show it, then fits the scan closer by START_MARGIN after a
    short rigid ICP (trimmed mean distance; rigid, as with scale a wrong start shrank onto a
    patch and matched closer); a quarter or half turn where it fits closer than the best of
    those by TURN_MARGIN."""
    some = np.arange(0, len(template_skin), max(1, len(template_skin) // START_VERTICES))
    scores = {}
    for angles in START_TILTS_DEG:
        rot = facing @ tilt(*angles)
        t = nose_tip_along(scan, rot[:, 2]) - rot @ template_skin[tip_vertex]
        fit = similarity_icp(
            template_skin[some], scan, False, START_ICP_ITERATIONS, 1.0, rot, t, tree=tree
        )
        d, _ = tree.query(apply_similarity(*fit, template_skin[some]))
        scores[angles] = float(d[d <= np.quantile(d, 0.8)].mean())
    upright = {a: v for a, v in scores.items() if abs(a[1]) < 90}
    best = min(upright, key=upright.get)
    if scores[best] > (1 - START_MARGIN) * scores[(0.0, 0.0)]:
        best = (0.0, 0.0)
    turned = min(scores, key=scores.get)
    if abs(turned[1]) >= 90 and scores[turned] <= (1 - TURN_MARGIN) * scores[best]:
        best = turned
    return facing @ tilt(*best), best
