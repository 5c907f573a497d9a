"""Non-rigid ICP of the template's skin onto a scan (Amberg, Romdhani & Vetter 2007).

`nonrigid_icp` runs the loop: for a decreasing stiffness schedule, closest points (rejecting
far matches, the scan's border (`scan_border`) and inconsistent normals), then one sparse solve
of a deformation model (`visemesh.registration.deformation`). `FreeSpace` pulls lip vertices
where the scanner saw past them behind the lip's edge. See the fit stage's docstring
(stages/fit.py) for the method as a whole.
"""

from __future__ import annotations

import numpy as np

from pipeline import InputError
from visemesh.formats import Faces, Points
from visemesh.geometry.mesh import boundary_vertices, edges_of, vertex_normals
from visemesh.geometry.sampling import SAMPLE_QUANTUM_M, position_sample
from visemesh.registration.deformation import FIT_METHODS
from visemesh.registration.lips import lip_edges_in_view
from visemesh.registration.mouth_view import mouth_interior_points
from visemesh.registration.params import Params


def scan_border(
    points: Points, neighbours: int = 12, normals: np.ndarray | None = None
) -> np.ndarray:
    """(n,) bool: points on a border of the scanned surface (a hole, the lip opening, the edge).

    A point whose k nearest neighbours' centroid lies far to one side of it (more than a third
    of their mean distance) sits on a border: inside a surface the neighbours surround it.
    Given the points' unit normals (n, 3), only the offset along the surface counts: the range
    noise moves a point off its neighbours' centroid along the normal, and at 0.4 mm of it
    (about a third of the points' spacing) that flagged so much of the face as border that the
    fit, its data faded there, diverged.
    """
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    d, idx = tree.query(points, k=neighbours + 1)
    off = points[idx[:, 1:]].mean(axis=1) - points
    if normals is not None:
        off = off - (off * normals).sum(axis=1, keepdims=True) * normals
    return np.linalg.norm(off, axis=1) > 0.33 * d[:, 1:].mean(axis=1)


MIN_SEEN_PAST = 3  # scan points on a vertex's ray, all further, for it to stand in free space
RAY_POINTS = 8  # ... looked at, at most
GATE_RAMP = 0.1  # a match's weight falls to 0 over this share of a limit beyond it


class FreeSpace:
    """What the scanner saw past: a lip vertex on a ray along which the scan's point lies
    further than the vertex (by `tolerance`) stands in free space; the rays near the opening
    pass the lips' edge and reach the teeth or the back of the mouth. A template's lip carries
    a strip of inner lip that no scan point matches (the scan's border is rejected), and left
    to the stiffness it stands up into the opening: on the demo's aa 6 mm above the true
    lower lip, where the camera sees the cavity, so that the baked lip there took the
    cavity's colour and a render showed lip where the person's mouth is open.

    `tuck` gives such a vertex the position on the ray of the nearest scan point (in the
    scanner's view) on its own lip's side (below it for the lower lip, above for the upper:
    the upper teeth level with the lips in E are no place for the lower lip) that lies no
    further than the vertex: just behind the lip edge that hid what lay behind, at the vertex's
    own distance or that point's, whichever is further. Coordinates as the caller's (the fit's
    normalised units); scanner (3,); up (3,) the head's up.
    """

    def __init__(
        self,
        scan: Points,
        scanner: np.ndarray,
        up: np.ndarray,
        tolerance: float,
        reach: float,
        k: int = 24,
    ):
        from scipy.spatial import cKDTree

        rel = scan - scanner
        self.dist = np.linalg.norm(rel, axis=1)
        self.dirs = rel / self.dist[:, None]
        self.tree = cKDTree(self.dirs)
        self.scanner, self.up, self.tolerance, self.k = scanner, up, tolerance, k
        self.reach = reach
        sample = position_sample(self.dirs, 2000, SAMPLE_QUANTUM_M / np.median(self.dist))
        spacing, _ = self.tree.query(self.dirs[sample], k=2)
        self.spacing = float(np.median(spacing[:, 1]))  # between rays, as directions
        self.radius = 1.5 * self.spacing  # a ray's own scan points

    def tuck(
        self, x: Points, side: np.ndarray, interior: np.ndarray | None = None
    ) -> tuple[np.ndarray, Points]:
        """x (m, 3) lip vertices, side (m,) -1 lower lip, +1 upper lip; interior (N,) bool the
        scan points known to lie in the mouth, or None. Returns (indices into x of those in
        free space with an edge to go behind, their targets (t, 3)).

        A ray onto the mouth's interior passes the lips whatever its depth (the upper teeth
        stand a few millimetres behind the lips' edge, inside the `tolerance` of a vertex
        that is itself behind the lip), and no interior point is an edge to go behind: on the
        demo's TH the lower lip's rim, tucked behind the upper teeth, stood 4 mm up into
        the opening between its landmarks."""
        rel = x - self.scanner
        dist = np.linalg.norm(rel, axis=1)
        vdir = rel / dist[:, None]
        d, nn = self.tree.query(vdir, k=RAY_POINTS, distance_upper_bound=self.radius)
        near = np.isfinite(d)
        seen = self.dist[np.minimum(nn, len(self.dist) - 1)]
        # Several of the ray's own points, every one of them further: one far point in a gap
        # between samples is not a view through.
        beyond = seen > dist[:, None] + self.tolerance
        if interior is not None:
            beyond |= interior[np.minimum(nn, len(self.dist) - 1)]
        past = (near.sum(axis=1) >= MIN_SEEN_PAST) & np.all(~near | beyond, axis=1)
        ids = np.flatnonzero(past)
        pick = np.full(len(ids), -1, np.int64)
        # Most lie next to the edge; the rest look as far as `reach` (the scan points within it,
        # from the spacing, with a margin).
        wide = int(
            np.clip(
                1.5 * np.pi * (self.reach / max(float(dist.mean()), 1e-9) / self.spacing) ** 2,
                self.k + 1,
                16 * self.k,
            )
        )
        for k in (self.k, wide):
            todo = np.flatnonzero(pick < 0)
            if len(todo) == 0:
                break
            v = ids[todo]
            _, rows = self.tree.query(vdir[v], k=min(k, len(self.dist)))
            own_side = side[v, None] * ((self.dirs[rows] - vdir[v, None]) @ self.up) > 0
            front = own_side & (self.dist[rows] <= dist[v, None] + self.tolerance)
            if interior is not None:
                front &= ~interior[rows]
            found = front.any(axis=1)  # neighbours come nearest first
            pick[todo[found]] = rows[found, np.argmax(front[found], axis=1)]
        ids, pick = ids[pick >= 0], pick[pick >= 0]
        # Only next to an edge: the stiffness brings the rest of a strip along.
        close = np.linalg.norm(self.dirs[pick] - vdir[ids], axis=1) * dist[ids] <= self.reach
        ids, pick = ids[close], pick[close]
        reach = np.maximum(dist[ids], self.dist[pick])
        return ids, self.scanner + self.dirs[pick] * reach[:, None]


def _gate(d: np.ndarray, thr: float, angle_deg: np.ndarray, max_angle_deg: float) -> np.ndarray:
    """A match's weight in [0, 1]: 1 within the distance and angle limits, falling linearly to
    0 over the next GATE_RAMP of each beyond them. A hard cut let one match that crossed a
    limit between two runs (after a jitter of 1e-9 m) move the fit by millimetres over the
    iterations after it."""
    by_distance = np.clip((thr * (1 + GATE_RAMP) - d) / (GATE_RAMP * thr), 0.0, 1.0)
    reach = max_angle_deg * (1 + GATE_RAMP)
    by_angle = np.clip((reach - angle_deg) / (GATE_RAMP * max_angle_deg), 0.0, 1.0)
    return by_distance * by_angle


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Degrees between rows of unit vectors a and b."""
    return np.degrees(np.arccos(np.clip((a * b).sum(axis=1), -1.0, 1.0)))


def nonrigid_icp(
    start: Points,
    faces: Faces,
    scan: Points,
    scan_normals: np.ndarray,
    scan_is_border: np.ndarray,
    landmark_ids: np.ndarray,
    landmark_pos: Points,
    landmark_w: np.ndarray,
    lip_weight: np.ndarray,
    params: Params,
    scale_m: float,
    mouth_loop: np.ndarray | None = None,
    head_axes: tuple[np.ndarray, np.ndarray] | None = None,
    scanner_m: np.ndarray | None = None,
    inner_lip_m: Points | None = None,
    rim_side: np.ndarray | None = None,
) -> tuple[Points, list[dict]]:
    """Deform `start` (n, 3) onto the scan; see the module docstring.

    Coordinates are divided by `scale_m` internally (about the face size) so that the stiffness
    values do not depend on units. landmark_ids (k,) vertex indices with target positions
    landmark_pos (k, 3) and weights landmark_w (k,). lip_weight (n,) in [0, 1] lowers the
    stiffness of edges near the lips. mouth_loop (k,) the inner-lip vertex loop and head_axes
    (forward, up) unit (3,): given both, scan points seen through the current mouth opening (the
    teeth, tongue and cavity: `mouth_interior_points`) are left out of the skin's data terms,
    and the scan's border points on the lips' inner edge pull the template's lip-opening rim
    (the inner-lip contour) through the reverse term. scanner_m (3,) where the scanner stood,
    given: lip vertices where it saw past them are tucked behind the lip edge it saw
    (`FreeSpace`), and, with rim_side (k,) (`loop_sides` of mouth_loop), the rim's vertices
    are pulled to the lips' edges it saw (`lip_edges_in_view`). Returns the deformed vertices
    and a per-step log.
    """
    from scipy.spatial import cKDTree

    if params.method not in FIT_METHODS:
        raise InputError(
            f"fit: unknown method {params.method!r}; methods are {sorted(FIT_METHODS)}"
        )
    c = start.mean(axis=0)
    x0 = (start - c) / scale_m
    p = (scan - c) / scale_m
    lm_pos = (landmark_pos - c) / scale_m
    n = len(x0)
    edges = edges_of(faces)
    lip_e = np.maximum(lip_weight[edges[:, 0]], lip_weight[edges[:, 1]])
    edge_w = 1.0 - (1.0 - params.lip_stiffness_scale) * lip_e
    # an edge's stiffness in units of the data term: scale by edges per vertex so a vertex's
    # neighbours weigh the same whatever the mesh resolution
    edge_w = edge_w * (n / len(edges))
    model = FIT_METHODS[params.method](x0, edges, edge_w)
    tree = cKDTree(p)
    t_border = boundary_vertices(faces, n)
    usable = np.where(~scan_is_border)[0]
    rev = usable[position_sample(p[usable], params.reverse_points, SAMPLE_QUANTUM_M / scale_m)]
    lip_ids = np.flatnonzero(lip_weight > 0)
    track_mouth = mouth_loop is not None and head_axes is not None and len(mouth_loop) > 2
    inmouth = np.zeros(len(p), bool)
    given_mouth = np.zeros(len(p), bool)
    if track_mouth:
        # scan points near the mouth: the only candidates for the interior
        mc = x0[mouth_loop].mean(axis=0)
        near_mouth = np.linalg.norm(p - mc, axis=1) < 0.045 / scale_m
        if inner_lip_m is not None:
            cand = np.where(near_mouth)[0]
            given_mouth[
                cand[mouth_interior_points(p[cand] * scale_m + c, inner_lip_m, *head_axes)]
            ] = True
    # Data weight by distance to the scan's border: matches fade in over border_fade_mm instead
    # of switching on and off between neighbouring vertices (which left the template's rim
    # jagged where it overhangs the scan).
    if params.border_fade_mm > 0 and scan_is_border.any():
        db, _ = cKDTree(p[scan_is_border]).query(p)
        fade = np.clip(db * scale_m * 1e3 / params.border_fade_mm, 0.0, 1.0)
        fade = fade * fade * (3 - 2 * fade)
    else:
        fade = (~scan_is_border).astype(float)
    free, on_edge = None, 0
    if scanner_m is not None and params.free_space_weight > 0:
        lips = np.flatnonzero(lip_weight > 0)
        up = head_axes[1] if head_axes is not None else np.array([0.0, 1.0, 0.0])
        free = FreeSpace(
            p,
            (np.asarray(scanner_m, np.float64) - c) / scale_m,
            up,
            params.free_space_mm * 1e-3 / scale_m,
            params.free_space_reach_mm * 1e-3 / scale_m,
        )
        # which lip each vertex belongs to: its side of the mouth's centre in the start
        centre = x0[mouth_loop].mean(axis=0) if track_mouth else x0[lips].mean(axis=0)
        lip_side = np.where((x0[lips] - centre) @ up > 0, 1.0, -1.0)
    # the rim's own lip edges: where the scanner saw past the lips (not the neutral's closed mouth)
    if free is None or not track_mouth or params.rim_edge_weight <= 0:
        rim_side = None
    x = x0.copy()
    steps = len(params.stiffness)
    log = []
    for k, alpha in enumerate(params.stiffness):
        frac = k / max(steps - 1, 1)
        thr = params.max_distance_mm + (params.final_distance_mm - params.max_distance_mm) * frac
        thr = thr * 1e-3 / scale_m
        for it in range(params.iterations_per_step):
            vn = vertex_normals(x, faces)
            if track_mouth and it == 0:
                # once per stiffness step: within one the loop moves a fraction of a millimetre
                cand = np.where(near_mouth)[0]
                inmouth[:] = given_mouth
                inmouth[
                    cand[
                        mouth_interior_points(
                            p[cand] * scale_m, x[mouth_loop] * scale_m, *head_axes
                        )
                    ]
                ] = True
            kq = params.data_neighbours
            d, idx = tree.query(x, k=kq)
            if kq > 1:
                # the local scan surface: mean position and normal of the k nearest points
                # (averages the range noise, and no single sample drags the vertex sideways)
                q = p[idx].mean(axis=1)
                nq = scan_normals[idx].sum(axis=1)
                nq /= np.maximum(np.linalg.norm(nq, axis=1, keepdims=True), 1e-12)
                brd = scan_is_border[idx].any(axis=1)
                idx_k = idx
                d, idx = d[:, 0], idx[:, 0]
            else:
                q, nq, brd = p[idx], scan_normals[idx], scan_is_border[idx]
            gate = _gate(d, thr, _angle_deg(vn, nq), params.max_normal_angle_deg)
            ok = ~brd & (gate > 0)
            if track_mouth:
                ok &= ~(inmouth[idx_k].any(axis=1) if kq > 1 else inmouth[idx])
            gate = gate * ok
            # point-to-plane target: the vertex moves onto the scan's tangent plane
            target = x + ((q - x) * nq).sum(1, keepdims=True) * nq
            target = (1 - params.point_to_point) * target + params.point_to_point * q
            # (not at the lips: the lip opening is a scan border the lips must reach)
            near_border = fade[idx] if kq == 1 else fade[idx_k].min(axis=1)
            diag = gate * np.maximum(near_border, lip_weight > 0)
            rhs = target * diag[:, None]
            # reverse term: scan points pull their nearest template vertex
            pulls = rev
            if params.reverse_lips_only:
                # only a point within a match's reach of a lip vertex can pull one
                if len(lip_ids):
                    reach = thr * (1 + GATE_RAMP)
                    lo, hi = x[lip_ids].min(axis=0) - reach, x[lip_ids].max(axis=0) + reach
                    pulls = rev[np.all((p[rev] >= lo) & (p[rev] <= hi), axis=1)]
                else:
                    pulls = rev[:0]
            dr, vi = cKDTree(x).query(p[pulls])
            gate_r = _gate(
                dr, thr, _angle_deg(vn[vi], scan_normals[pulls]), params.max_normal_angle_deg
            )
            okr = ~t_border[vi] & (gate_r > 0)
            if params.reverse_lips_only:
                okr = okr & (lip_weight[vi] > 0)
            if track_mouth:
                okr &= ~inmouth[pulls]
            wr = params.reverse_weight * okr * gate_r * (n / len(rev))
            np.add.at(diag, vi, wr)
            np.add.at(rhs, vi, wr[:, None] * p[pulls])
            tucked = 0
            if free is not None:
                # replaces the vertex's data and reverse terms: what they matched lies beyond it
                ids_fs, target_fs = free.tuck(x[lips], lip_side, inmouth if track_mouth else None)
                w_fs = params.free_space_weight
                diag[lips[ids_fs]] = w_fs
                rhs[lips[ids_fs]] = w_fs * target_fs
                tucked = len(ids_fs)
            if rim_side is not None:
                if it == 0:  # once per stiffness step, as the interior above
                    rim_ids, rim_edge = lip_edges_in_view(
                        p,
                        free.scanner,
                        head_axes,
                        x[mouth_loop],
                        rim_side,
                        free.spacing,
                        params.rim_edge_window_mm * 1e-3 / scale_m,
                        params.rim_edge_jump_mm * 1e-3 / scale_m,
                        scale_m,
                    )
                diag[mouth_loop[rim_ids]] += params.rim_edge_weight
                rhs[mouth_loop[rim_ids]] += params.rim_edge_weight * rim_edge
                on_edge = len(rim_ids)
            # landmarks
            np.add.at(diag, landmark_ids, params.landmark_weight * landmark_w)
            np.add.at(rhs, landmark_ids, params.landmark_weight * landmark_w[:, None] * lm_pos)
            x = model.solve(alpha, diag + 1e-8, rhs)
        log.append(
            {
                "stiffness": alpha,
                "matched": int(ok.sum()),
                "tucked": tucked,
                "rim_on_edge": on_edge,
                "mean_distance_mm": float(d[ok].mean() * scale_m * 1e3) if ok.any() else None,
            }
        )
    return x * scale_m + c, log
