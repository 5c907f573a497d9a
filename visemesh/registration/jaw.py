"""The jaw's hinge, and a viseme's start with its jaw turned and its lips stretched.

The hinge (`jaw_pivot`, `hinge`) and the angle that lays a chin onto a surface (`jaw_angle`),
shared by the interior's placement and the fit's start; how much each skin vertex follows the
jaw (`jaw_weights`, harmonic: `harmonic_weights`); the start turned to the opening found
(`open_jaw`) and stretched sideways to the mouth's corners found (`stretch_to_corners`).
"""

from __future__ import annotations

import numpy as np

from visemesh.formats import Faces, Points
from visemesh.geometry.mesh import edges_of, umeyama
from visemesh.registration.generic_face import SKIN
from visemesh.registration.regions import Regions, head_and_jaw_regions

# The jaw's hinge: the condyles sit level with the top of the jaw line (iBUG 0 and 16), just in
# front of the ears, about 8 cm behind the lips.
JAW_PIVOT_BEHIND_LIPS_M = 0.080
JAW_MIN_DEG, JAW_MAX_DEG = -3.0, 35.0  # the hinge angles searched: at rest the teeth meet


def hinge(theta: float, pivot: np.ndarray, side: np.ndarray):
    """The rotation by theta (radians) about the unit axis `side` through `pivot`, as a
    function (m, 3) -> (m, 3)."""
    k = np.array([[0.0, -side[2], side[1]], [side[2], 0.0, -side[0]], [-side[1], side[0], 0.0]])
    rot = np.eye(3) + np.sin(theta) * k + (1.0 - np.cos(theta)) * (k @ k)  # Rodrigues
    return lambda x: pivot + (x - pivot) @ rot.T


def jaw_pivot(
    rest: Points, lm: np.ndarray, s_r: float, r_r: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(pivot (3,), side (3,) unit): the jaw's hinge for a fit `rest` (n, 3) of the template,
    whose iBUG landmarks are vertices `lm` (68,) and which the similarity (s_r, r_r) takes
    from the template's frame: level with iBUG 0/16 and JAW_PIVOT_BEHIND_LIPS_M behind the
    lips (scaled with the face), about the head's left-right axis."""
    side = r_r @ np.array([1.0, 0.0, 0.0])
    fwd = r_r @ np.array([0.0, 0.0, 1.0])
    ears = 0.5 * (rest[lm[0]] + rest[lm[16]])
    lips = 0.5 * (rest[lm[62]] + rest[lm[66]])
    return ears + ((lips - ears) @ fwd - JAW_PIVOT_BEHIND_LIPS_M * s_r) * fwd, side


def jaw_angle(chin: Points, distance, pivot: np.ndarray, side: np.ndarray) -> float:
    """The hinge angle (radians) about the axis `side` (unit, (3,)) through `pivot` that lays
    the neutral's chin vertices `chin` (k, 3) best onto a surface: `distance` maps points
    (m, 3) to their distances (m,) from it (the viseme's fitted skin brought into the
    neutral's head frame, or its scan).

    Shape, not correspondence: the fit's vertices slide along the smooth chin (on the demo's
    wide-open viseme most chin vertices had moved through half the angle the chin point had),
    but the surface itself is where the scan put it. A grid of whole degrees, then tenths around
    the best, minimising the trimmed mean squared distance.
    """

    def cost(theta):
        d = distance(hinge(theta, pivot, side)(chin))
        return float(np.mean(np.sort(d)[: max(1, int(0.8 * len(d)))] ** 2))

    coarse = np.radians(np.arange(JAW_MIN_DEG, JAW_MAX_DEG + 1.0, 1.0))
    best = coarse[int(np.argmin([cost(t) for t in coarse]))]
    fine = best + np.radians(np.arange(-1.0, 1.01, 0.1))
    return float(fine[int(np.argmin([cost(t) for t in fine]))])


def harmonic_weights(n: int, faces: Faces, zero: np.ndarray, one: np.ndarray) -> np.ndarray:
    """(n,) in [0, 1]: the harmonic function on the mesh's edge graph that is 0 on the vertex
    ids `zero`, 1 on `one` and smooth elsewhere (a uniform-Laplacian Dirichlet problem)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    e = edges_of(faces)
    adj = sp.coo_matrix(
        (np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), (n, n)
    ).tocsr()
    lap = (sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj).tocsr()
    w = np.zeros(n)
    w[one] = 1.0
    fixed = np.zeros(n, bool)
    fixed[zero] = fixed[one] = True
    free = np.where(~fixed)[0]
    reachable = np.asarray(adj[free].sum(axis=1)).ravel() > 0
    if len(free):
        a = lap[free][:, free] + sp.eye(len(free)) * 1e-9
        w[free] = spla.spsolve(a.tocsc(), -(lap[free][:, fixed] @ w[fixed]))
        w[free[~reachable]] = 0.0
    return np.clip(w, 0.0, 1.0)


def jaw_weights(
    tmpl: Points, faces: Faces, lm_skin: np.ndarray, loop: np.ndarray, regions: Regions
) -> np.ndarray:
    """(n,) in [0, 1]: how much each skin vertex of the template follows the jaw.

    1 on the lower half of the inner-lip loop (between iBUG 60 and 64, through 66), on the
    chin's patch and below the chin; 0 on the upper half and the upper face; harmonic between,
    so the mouth corners and cheeks take a share and nothing tears at the corners.
    """
    lm = np.maximum(lm_skin, 0)
    pos = {
        k: int(np.argmin(np.linalg.norm(tmpl[loop] - tmpl[lm[k]], axis=1))) for k in (60, 64, 66)
    }
    a, b = sorted((pos[60], pos[64]))
    arc = np.arange(a + 1, b)
    other = np.r_[np.arange(b + 1, len(loop)), np.arange(0, a)]
    lower_arc, upper_arc = (arc, other) if a < pos[66] < b else (other, arc)
    _, chin = head_and_jaw_regions(tmpl, np.full(len(tmpl), SKIN), lm)
    up = tmpl[lm[27]] - tmpl[lm[8]]
    up /= np.linalg.norm(up)
    below_chin = (tmpl - tmpl[lm[8]]) @ up < 0
    one = np.unique(np.r_[loop[lower_arc], np.where(chin | below_chin)[0]])
    zero = np.unique(np.r_[loop[upper_arc], np.where(regions.upper)[0]])
    return harmonic_weights(len(tmpl), faces, zero, np.setdiff1d(one, zero))


def open_jaw(
    start: Points,
    tmpl: Points,
    faces: Faces,
    lm_skin: np.ndarray,
    loop: np.ndarray,
    regions: Regions,
    scan: Points,
    scan_normals: np.ndarray,
    lower_inner_lip: np.ndarray | None = None,
) -> tuple[Points, float]:
    """The neutral fit `start` (n, 3) (already aligned on this viseme's upper face) with its
    jaw turned, applied by `jaw_weights`: the hinge angle that takes the start's lower inner-lip
    midpoint (iBUG 66) nearest to `lower_inner_lip` (3,) where the scan's profile found it
    (lip_features), else the angle that lays the chin's patch onto the scan (point-to-plane on
    the 4 nearest scan points; a smooth chin lets it slide, and it found 2.8 of about 10 deg on
    ICT's "aa"). The fit then starts from an open mouth on open visemes: starting closed, the
    lips slid under the open mouth's skin (on ICT's "aa" the lower inner lip stayed 18 mm too
    high). Returns (vertices (n, 3), angle in degrees)."""
    lm = np.maximum(lm_skin, 0)
    s_r, r_r, _ = umeyama(tmpl[regions.upper], start[regions.upper])
    pivot, side = jaw_pivot(start, lm, s_r, r_r)
    if lower_inner_lip is not None:
        # the opening's bottom edge found on the scan (lip_features): the angle that takes the
        # start's lower inner-lip midpoint (iBUG 66) nearest to it
        target = np.asarray(lower_inner_lip, np.float64)[None]
        theta = jaw_angle(
            start[[lm[66]]], lambda x: np.linalg.norm(x - target, axis=1), pivot, side
        )
    else:
        from scipy.spatial import cKDTree

        _, chin = head_and_jaw_regions(tmpl, np.full(len(tmpl), SKIN), lm)
        tree = cKDTree(scan)

        def distance_to_scan(x):
            _, idx = tree.query(x, k=4)
            q = scan[idx].mean(axis=1)
            nq = scan_normals[idx].sum(axis=1)
            nq /= np.maximum(np.linalg.norm(nq, axis=1, keepdims=True), 1e-12)
            return np.abs(((x - q) * nq).sum(1)) + 0.1 * np.linalg.norm(x - q, axis=1)

        theta = jaw_angle(start[chin], distance_to_scan, pivot, side)
    w = jaw_weights(tmpl, faces, lm_skin, loop, regions)
    moved = hinge(theta, pivot, side)(start)
    return start + w[:, None] * (moved - start), float(np.degrees(theta))


def stretch_to_corners(
    start: Points,
    lm_skin: np.ndarray,
    regions: Regions,
    right: np.ndarray,
    left: np.ndarray,
    axes: tuple[np.ndarray, np.ndarray],
) -> tuple[Points, float]:
    """The start `start` (n, 3) with the mouth stretched sideways so that its corners (iBUG 48,
    54: skin vertices lm_skin[48], lm_skin[54]) reach those found on the scan, `right` (48) and
    `left` (54) (3,) each; axes (forward, up) of the head.

    The lips are a band between their corners and stretch along it as a band does: on ICT's
    spread "E" every lip landmark's distance from the midline grew by the corners' own factor
    (1.20-1.33 against 1.21), and on the rounded "oh" and "ou" the corners and the inner lip came
    in together. The corners alone, pulled by the landmark term, moved only the vertices about
    them (a membrane's pull at a point stays local), and the lips between stayed where the
    neutral had them, 4-6 mm in toward the midline on E. So distances from the corners' midpoint
    are scaled by the found corners' distance apart over the start's (the midpoint moves to the
    found one), fully on the lips and fading to nothing lip_radius_mm from them
    (`Regions.lips`, smoothed). Returns (vertices, the factor)."""
    fwd, up = axes
    lateral = np.cross(up, fwd)
    lateral /= np.linalg.norm(lateral)
    u = start @ lateral
    start_right, start_left = u[lm_skin[48]], u[lm_skin[54]]
    found_right, found_left = float(right @ lateral), float(left @ lateral)
    factor = (found_left - found_right) / (start_left - start_right)
    stretched = 0.5 * (found_right + found_left) + (u - 0.5 * (start_right + start_left)) * factor
    w = regions.lips * regions.lips * (3 - 2 * regions.lips)
    return start + (w * (stretched - u))[:, None] * lateral, round(float(factor), 4)
