"""Fit: the generic template deformed onto one viseme's scan (the paper's personal wireframe).

Inputs:  clean_scan  PLY point cloud with outward normals, metres, scanner frame (cleanup[v])
         template    template.npz (template)
         landmarks   landmarks.json, iBUG-68 points on the scan, possibly empty (capture[v])
         scanner     scanner.json, where the scanner stood (capture[v])
         neutral     fitted.npz of the neutral viseme (fit[neutral]); None on the neutral itself
Outputs: fitted      fitted.npz: vertices (n, 3) float32 metres, faces, part, landmarks as the
                     template; the mouth interior placed for this viseme (stages/interior.py)
         report      fit.json: scan-to-surface distances (mean, p95, max) over the face and the
                     lips, landmark sources, alignment, each step (timings go to the log: the
                     same inputs give the same bytes)
         error_map   fit_error.png: the scan-to-surface distance mapped on the mesh
         landmarks_out  landmarks.json: where the template's 68 landmarks ended up

Method
------
1. Rigid alignment with scale (Umeyama 1991) from the landmarks that do not move with the mouth
   (brows, eyes, nose) when at least four are known and so are the 20 lip landmarks (with
   fewer, the lips come from the scan's profiles, which need the geometry's start: the
   landmarks' is taken only where the geometry's puts them over STABLE_APART_M off, and the
   profiles give the lip landmarks not given); otherwise from the scanner's viewing
   direction and the nose tip (or that start tipped back or forward by 10 or 20 degrees, or
   leaned 10 to a shoulder, where the skin then fits the scan clearly closer:
   `tilted_start`), refined by trimmed similarity ICP over the upper face. A viseme other than
   the neutral starts from the neutral fit, aligned rigidly (no scale: same person) on the
   upper face.
2. Non-rigid ICP in the manner of Amberg, Romdhani & Vetter 2007, "Optimal step nonrigid ICP
   algorithms for surface registration" (CVPR): for a decreasing stiffness schedule, repeat
   {closest points, reject matches that are far, on the scan's border or with inconsistent
   normals; solve one sparse linear least-squares problem (data + stiffness + landmarks)}.
   Stiffness is lower around the lips. Given landmarks are first put onto the scan's surface
   along its normal (`onto_scan`; not the inner lip's where the lips meet, which lie in the
   crease), and the given lip landmarks' independent errors are reduced by priors on how they
   moved (`lip_landmark_prior`: contour neighbours, mirror partners, paired corners); the scan
   cannot correct a landmark's error along the surface, but for an open mouth's midline inner
   lip (62, 66) it shows the lip's edge (`lip_edge_height`); the jaw line's landmarks, on the
   template's outline, each carry the outline about them (`landmark_patches`: one vertex
   pulled alone drew a spike). With no lip landmarks given,
   landmarks come from the scan's geometry (stages/lip_features.py: the lips' profiles, the
   meeting line or opening, the mouth's corners), and a viseme's start has its jaw turned to
   the opening found (`open_jaw`) and its lips stretched sideways to the corners found
   (`stretch_to_corners`). The data target is point-to-plane on the mean of the
   4 nearest scan points (no tangential pull: point-to-point pulls crumpled the mesh, 3-8 % of
   triangles collapsed), and data weights fade in over 6 mm from the scan's border (not at the
   lips) so that the template's rim where it overhangs the scan stays smooth. Besides
   template->scan matches, scan points pull their closest template vertex (the symmetric
   term), which lets an open mouth's lips follow the scan instead of sliding under it;
   matches whose template end lies on the template's border are dropped, as Amberg drops
   matches on the target's border. Scan points seen through the
   current mouth opening (the person's teeth, tongue and cavity: `mouth_interior_points`), and
   inside the given inner-lip landmarks' contour, are left out of the skin's data terms, and
   fit.json measures them apart, against the placed interior, instead of counting them as lip
   error. A lip vertex where the scanner saw past it (the scan's point on that ray lies
   further) is pulled behind the edge of its own lip that hid what lay beyond (`FreeSpace`):
   no match holds the template's inner lip, which otherwise stands up into the opening.
   Two deformation models (``method=``):
   * "Amberg 2007": one affine 3x4 transform per vertex, stiffness on the difference of
     neighbours' transforms (the paper's formulation; a 4n x 4n sparse solve per iteration).
   * "membrane" (default): one displacement per vertex, stiffness on the change of each edge
     vector; the same loop, with an n x n system shared by x, y and z, about 15x faster to
     factorise, which is what the ~5 s per viseme budget allows on two cores.
3. The mouth interior is placed from the fitted skin (stages/interior.py).
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import InputError, Stage, StageContext

from visemesh.formats import Faces, Points, read_ply, write_json
from visemesh.registration.generic_face import SKIN
from stages.params_check import check_params
from visemesh.rendering.plots import figure, inside_polygon, save_png

# The logger ctx.log wraps for this stage: `fit_skin` works on arrays and has no ctx.
log = logging.getLogger(__name__)

VERSION = 92  # 92: quarter-turn starts, up +z where the scanner looks along y; 91: an
#              upside-down start (a depth camera's frame);
#              90: with some landmarks but not all the lips', the geometry's start and the
#              profiles for the lip landmarks not given; 89: without landmarks, the
#              neutral's start tipped or leaned where it fits closer (88: tipped only);
#              87: with no landmarks, a lone profile bin in front dropped, the opening
#              followed across a shallow stretch, a flat opening followed as a crease;
#              86: with no landmarks, a lip border no profile shows placed the start's lip
#              height from the opening's edge, and the midline's surface ends at a step
#              one bin's worth behind it; 85: with no landmarks, a viseme's lips stretched
#              sideways to the corners found, its side profiles read that much wider where
#              the mouth widened; 80: cavity vertices in front of the skin pushed back
#              behind it (81: the neutral's lower row also taking the upper's depth
#              change, -0.3 dB, DD -2.2; 82: the lower row pushed by its crown, its roots
#              folded, -0.05 dB, aa +0.2,
#              oh -0.4; 83: the lower row placed in occlusion with the upper one, -0.17 dB,
#              aa -1.5, nn -1.2, oh +0.4, ou +0.7; 84: 83 and 82 together, the same:
#              experiments); 77: the upper row's height costs 3x its depth in the
#              rays' shift, and a band front 6 mm behind it is no crown (75, 76 were steps to
#              it; 78, 79 the arch carried 8, 12 mm: +0.03 dB, experiments); 71: the arch's
#              profile carried 5 mm past its outer columns; 69: the neutral's
#              upper row keeps its depth behind the lips, and the row is bent to the dental arch
#              the scan saw (65-68 were steps to it); 63: jaw-line landmarks carry the outline
#              about them; 34-36, 38, 40, 46, 47, 49, 51, 55-62, 64 and 70 (teeth pushed back by
#              their edge toward the opening, the rest folded behind the skin: -0.2 dB; 72 the
#              same after session 9's bake changes: -0.01 dB, aa +0.35, CH, oh -0.25; 73 the
#              head's motion from the skin above the upper nose only: -0.9 dB; 74 that motion
#              rigid, without scale: -0.24 dB, CH +1.1, ou +0.7, kk -4.2, blends -0.6) were
#              experiments (their cache entries may remain)

# the template's own frame: it faces +z with +y up (head_axes carries these to each fit)
TEMPLATE_AXES = (np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]))
# iBUG-68 groups used by the fit
JAW_LANDMARKS = tuple(range(0, 17))    # the jaw line: on the template's outline
STABLE_LANDMARKS = tuple(range(17, 48))          # brows, nose, eyes: do not move with the mouth
LIP_LANDMARKS = tuple(range(48, 68))
INNER_LIP = tuple(range(60, 68))
OUTER_LIP = tuple(range(48, 60))
COLUMN_HALF_WIDTH_M = 0.0015   # `lip_edges_in_view`: its image columns at least this wide
GAP_M = 0.002                  # ... an empty stretch this long in one ends the lip
BEYOND_M = 0.001               # ... and so does one this long seen past it
EDGE_REACH_M = 0.0025      # an open lip's edge found further from a given 62 or 66 is not its own
STABLE_APART_M = 0.02      # the scan's geometry lost the head where its start puts the given
                           # brow, eye and nose landmarks this far off (rms; ICT's: 9 mm)
# each inner-lip landmark's partner across the mouth's opening (upper <-> lower lip)
ACROSS_OPENING = {61: 67, 62: 66, 63: 65, 65: 63, 66: 62, 67: 61}
_MIRROR_PAIRS = ((48, 54), (49, 53), (50, 52), (59, 55), (58, 56), (60, 64), (61, 63), (67, 65),
                 (51, 51), (57, 57), (62, 62), (66, 66))
LIP_MIRROR = {**dict(_MIRROR_PAIRS), **{b: a for a, b in _MIRROR_PAIRS}}


@dataclass(frozen=True)
class Params:
    method: str = "membrane"
    # stiffness schedule (dimensionless, per edge, relative to unit data weight per vertex)
    stiffness: tuple = (50.0, 20.0, 8.0, 3.0, 1.2, 0.5, 0.25, 0.1)
    iterations_per_step: int = 3
    lip_stiffness_scale: float = 0.35       # edges within lip_radius_mm of the lips
    lip_radius_mm: float = 12.0
    landmark_weight: float = 10.0           # per landmark, relative to one vertex's data term
    jaw_patch_share: float = 0.9            # of a jaw-line landmark's weight, spread over the
    jaw_patch_sigma_mm: float = 5.0         # ... outline about it (Gaussian; 0: its vertex alone)
    reverse_weight: float = 1.5            # the scan -> template term, per scan point
    reverse_points: int = 12000             # scan points used for the reverse term
    reverse_lips_only: bool = True          # reverse term only for vertices near the lips
    point_to_point: float = 0.0             # share of point-to-point in the data target
    data_neighbours: int = 4                # scan points averaged into each data target
    max_distance_mm: float = 12.0           # first step; falls to final_distance_mm
    final_distance_mm: float = 4.0
    max_normal_angle_deg: float = 60.0
    border_neighbours: int = 12
    border_fade_mm: float = 6.0             # data weight ramps from 0 at the scan border to 1
    icp_iterations: int = 25
    min_scan_points: int = 2000
    jaw_start: bool = True                  # a viseme starts with its jaw turned to the opening
    jaw_start_with_landmarks: bool = False  # ... also when lip landmarks are given (to the
                                            # chin). Off: ICT PP's lips p95 went 1.1 -> 3.1 mm
                                            # and the demo's E texture 31.0 -> 27.9 dB; to the
                                            # given 66 it overshot on ICT aa (12 deg for 3.5)
    profile_landmarks: bool = True          # none given: lip landmarks from the scan (lip_features)
    profile_window_mm: float = 8.0          # ... each searched this far from its prediction
    profile_weight: float = 1.0             # ... weight of each, relative to a given landmark
    corner_stretch: bool = True             # ... a viseme's lips start stretched sideways to
                                            # the corners found (`stretch_to_corners`), and
                                            # the profiles off the midline are read that much
                                            # wider where the mouth widened
    free_space_weight: float = 1.0          # a lip vertex where the scanner saw past it is
                                            # pulled behind the lip edge that it saw (0: off)
    free_space_mm: float = 2.0              # ... seen this much further than the vertex
    free_space_reach_mm: float = 3.0        # ... from an edge at most this far (the scanner's view)
    # priors on the given lip landmarks' displacements (`lip_landmark_prior`; 0: off)
    lip_contour_smoothing: float = 0.25     # ... toward their contour neighbours'
    lip_symmetry: float = 0.3               # ... toward their mirrored left-right partner's
    lip_corner_pairing: float = 0.4         # ... outer and inner mouth corner toward each other
    lip_prior_tolerance_mm: float = 4.0     # ... a prior this far off weighs half
    lip_edge_share: float = 0.7             # an open mouth's 62 and 66 move this share of the
                                            # way to the lip's edge on the scan (0: off)
    lip_edge_opening_mm: float = 6.0        # ... where the given 62 and 66 are this far apart
    lips_apart_mm: float = 3.0              # inner-lip landmarks this far from their partner
                                            # across the opening are on its edge, not in the crease
    landmarks_onto_scan_mm: float = 2.0     # a given landmark this near the scan's surface is
                                            # moved onto it (0: off)
    rim_edge_weight: float = 2.0            # the lip-opening rim pulled to the lips' edges the
                                            # scanner saw (`lip_edges_in_view`; 0: off)
    rim_edge_window_mm: float = 6.0         # ... each looked for this far from its rim vertex
    rim_edge_jump_mm: float = 3.0           # ... past it the next sample is this much further

    def __post_init__(self) -> None:
        check_params(
            self, choices={"method": FIT_METHODS},
            counts=("iterations_per_step", "reverse_points", "data_neighbours",
                    "border_neighbours", "min_scan_points"),
            non_negative=("stiffness", "icp_iterations", "lip_stiffness_scale",
                          "landmark_weight", "jaw_patch_sigma_mm", "reverse_weight",
                          "border_fade_mm", "profile_weight", "free_space_weight",
                          "free_space_mm", "free_space_reach_mm", "lip_edge_opening_mm",
                          "lips_apart_mm", "landmarks_onto_scan_mm", "rim_edge_weight"),
            positive=("lip_radius_mm", "max_distance_mm", "final_distance_mm",
                      "profile_window_mm", "lip_prior_tolerance_mm", "rim_edge_window_mm",
                      "rim_edge_jump_mm"),
            fractions=("jaw_patch_share", "point_to_point", "lip_contour_smoothing",
                       "lip_symmetry", "lip_corner_pairing", "lip_edge_share"),
            ranges={"max_normal_angle_deg": (0, 180)})


def _check_points(points: np.ndarray, name: str) -> None:
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise InputError(f"{name}: points must be finite (n, 3), got {points.shape}")


# --------------------------------------------------------------------------- small geometry


def umeyama(src: Points, dst: Points, with_scale: bool = True,
            weights: np.ndarray | None = None) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity dst ~ s R src + t (Umeyama 1991).

    src, dst : (k, 3) float64, corresponding points.  Returns (s, R (3, 3), t (3,)).
    """
    w = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    a, b = src - mu_s, dst - mu_d
    cov = (b * w[:, None]).T @ a
    u, sig, vt = np.linalg.svd(cov)
    d = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2, 2] = -1.0
    rot = u @ d @ vt
    var = (w * (a ** 2).sum(1)).sum()
    s = float(np.trace(np.diag(sig) @ d) / var) if with_scale else 1.0
    return s, rot, mu_d - s * rot @ mu_s


def vertex_normals(vertices: Points, faces: Faces) -> np.ndarray:
    """Area-weighted unit vertex normals, (n, 3) float64."""
    fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                  vertices[faces[:, 2]] - vertices[faces[:, 0]])
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-20)


def edges_of(faces: Faces) -> np.ndarray:
    """Unique undirected edges (r, 2) int64, sorted."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    return np.unique(e.astype(np.int64), axis=0)


def boundary_vertices(faces: Faces, n: int) -> np.ndarray:
    """(n,) bool: vertices on an edge used by exactly one face."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    u, c = np.unique(e, axis=0, return_counts=True)
    out = np.zeros(n, bool)
    out[u[c == 1].ravel()] = True
    return out


def closest_points_on_mesh(points: Points, vertices: Points, faces: Faces,
                           candidates: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Closest point of a triangle mesh to each query point.

    points : (q, 3), vertices (n, 3), faces (m, 3). Triangles are searched among the
    `candidates` whose centroids are nearest (exact for meshes whose triangles are small
    compared with the query distances, which holds for fitted faces and their scans).
    Returns (distance (q,) float64, closest (q, 3) float64), metres in, metres out.
    """
    return mesh_query(vertices, faces, candidates)(points)


def mesh_query(vertices: Points, faces: Faces, candidates: int = 12):
    """`closest_points_on_mesh` for one mesh queried many times: its triangles and their
    centroids' k-d tree are built once. Returns a function points -> (distance, closest)."""
    from scipy.spatial import cKDTree
    tri = vertices[faces]
    tree = cKDTree(tri.mean(axis=1))
    k = min(candidates, len(faces))

    def query(points: Points) -> tuple[np.ndarray, np.ndarray]:
        _, cand = tree.query(points, k=k)
        cand = cand.reshape(len(points), k)
        best_d = np.full(len(points), np.inf)
        best_p = np.zeros_like(points)
        for j in range(k):
            t = tri[cand[:, j]]
            p = _closest_on_triangles(points, t[:, 0], t[:, 1], t[:, 2])
            d = np.linalg.norm(points - p, axis=1)
            better = d < best_d
            best_d[better], best_p[better] = d[better], p[better]
        return best_d, best_p

    return query


def _closest_on_triangles(p, a, b, c):
    """Vectorised closest point on triangles abc to points p (Ericson, Real-Time Collision
    Detection, 5.1.5), all (q, 3)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - b
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - c
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    denom = np.where(np.abs(denom) < 1e-30, 1e-30, denom)
    v = vb / denom
    w = vc / denom
    out = a + ab * v[:, None] + ac * w[:, None]          # interior
    # edges and vertices, in reverse priority so the right region wins
    with np.errstate(divide="ignore", invalid="ignore"):
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        out[m] = (b + (c - b) * t_bc[:, None])[m]
        t_ac = d2 / (d2 - d6)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out[m] = (a + ac * t_ac[:, None])[m]
        t_ab = d1 / (d1 - d3)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out[m] = (a + ab * t_ab[:, None])[m]
    m = (d6 >= 0) & (d5 <= d6)
    out[m] = c[m]
    m = (d3 >= 0) & (d4 <= d3)
    out[m] = b[m]
    m = (d1 <= 0) & (d2 <= 0)
    out[m] = a[m]
    return out


def scan_border(points: Points, neighbours: int = 12, normals: np.ndarray | None = None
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


def mouth_interior_points(scan: Points, loop_xyz: Points, forward: np.ndarray,
                          up: np.ndarray, margin_m: float = 0.0015) -> np.ndarray:
    """(N,) bool: scan points the scanner saw through the mouth opening.

    scan (N, 3) and loop_xyz (k, 3) the fitted inner-lip loop in order, metres; forward, up (3,)
    the head's axes. These are the person's teeth, tongue and mouth cavity, which the skin does
    not model. A point is in the mouth when, seen along the head's axis, it lies inside the loop
    and either more than `margin_m` from it (the fitted loop is known to about a millimetre, and
    no skin lies in the opening) or also behind the lips (`interior.mouth_points`, the test
    that places the interior on these points, so skin and interior split the scan one way).
    The depth test alone misses teeth that stand level with the lips' inner edge.
    """
    from visemesh.registration.interior import mouth_points
    scan = np.asarray(scan, np.float64)
    loop_xyz = np.asarray(loop_xyz, np.float64)
    forward, up = np.asarray(forward, np.float64), np.asarray(up, np.float64)
    to2 = np.stack([np.cross(up, forward), up], axis=1)
    poly, q = loop_xyz @ to2, scan @ to2
    inside = inside_polygon(poly, q)
    out = mouth_points(scan, loop_xyz, forward, up)
    if inside.any():
        a, ab = poly, np.roll(poly, -1, axis=0) - poly
        qi = q[inside]
        t = np.clip(((qi[:, None] - a[None]) * ab[None]).sum(2)
                    / np.maximum((ab ** 2).sum(1), 1e-18), 0, 1)
        dist = np.linalg.norm(qi[:, None] - (a[None] + t[..., None] * ab[None]), axis=2).min(1)
        out[np.flatnonzero(inside)[dist > margin_m]] = True
    return out


def head_axes(template_skin: Points, fitted_skin: Points, upper: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """(forward, up) unit (3,): the template's +z and +y carried by the rotation that takes its
    upper face (`upper` (n,) bool) onto the fitted one."""
    _, rot, _ = umeyama(template_skin[upper], fitted_skin[upper], True)
    return rot @ TEMPLATE_AXES[0], rot @ TEMPLATE_AXES[1]


# --------------------------------------------------------------------------- template regions


@dataclass(frozen=True)
class Regions:
    """Vertex sets of the template's skin, found from its landmarks (any template)."""

    upper: np.ndarray       # (n,) bool: above the nose base: rigid across visemes
    lips: np.ndarray        # (n,) float in [0, 1]: 1 on the lips, falling to 0 at lip_radius
    lip_eval: np.ndarray    # (n,) bool: the lip region used for the lip error figures


def template_regions(vertices: Points, landmarks: np.ndarray, lip_radius_m: float) -> Regions:
    from scipy.spatial import cKDTree
    lm = vertices[landmarks]
    up = lm[27] - lm[8]
    up /= np.linalg.norm(up)
    height = (vertices - lm[33]) @ up
    upper = height > 0.004
    lip_pts = lm[list(LIP_LANDMARKS)]
    # dense lip contour: landmarks plus midpoints, so the falloff follows the lip line
    contour = np.concatenate([lip_pts, (lip_pts + np.roll(lip_pts, 1, axis=0)) / 2])
    d, _ = cKDTree(contour).query(vertices)
    lips = np.clip(1.0 - d / lip_radius_m, 0.0, 1.0)
    return Regions(upper=upper, lips=lips, lip_eval=d < 0.006)


# --------------------------------------------------------------------------- rigid alignment


def _apply(s: float, rot: np.ndarray, t: np.ndarray, x: Points) -> Points:
    return s * x @ rot.T + t


def similarity_icp(src: Points, target: Points, with_scale: bool, iterations: int,
                   s: float = 1.0, rot: np.ndarray | None = None,
                   t: np.ndarray | None = None, trim: float = 0.8, tree=None):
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
        moved = _apply(s, rot, t, src)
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
START_TILTS_DEG = ((0.0, 0.0), (-20.0, 0.0), (-10.0, 0.0), (10.0, 0.0), (20.0, 0.0),
                   (0.0, -10.0), (0.0, 10.0), (0.0, 90.0), (0.0, -90.0), (0.0, 180.0))
START_ICP_ITERATIONS = 15      # each start's rigid ICP, scored
START_VERTICES = 600           # ... on about this many of the skin's vertices
START_MARGIN = 0.05            # a tilted start is taken where it fits this much closer (ICT's
                               # frontal neutral: +10 deg 1.3 % closer, and 1 mm worse)


def nose_tip_along(scan: Points, forward: np.ndarray) -> np.ndarray:
    """Where a face looking along `forward` (3,) unit has its nose tip on the scan: the mean of
    the points furthest along it among those within 40 mm of the line through the cloud's
    middle along it."""
    centre = np.median(scan, axis=0)
    near = np.linalg.norm(np.cross(scan - centre, forward), axis=1) < 0.04
    if not near.any():
        near[:] = True
    depth = (scan - centre) @ forward
    return scan[near][np.argsort(depth[near])[-max(5, near.sum() // 500):]].mean(axis=0)


def initial_alignment(template_skin: Points, tmpl_landmarks: np.ndarray, scan: Points,
                      scan_landmarks: dict[int, np.ndarray], scanner_m: np.ndarray,
                      upper: np.ndarray, icp_iterations: int):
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
        rot, angles = tilted_start(template_skin, tmpl_landmarks[30], scan, tree,
                                   np.column_stack([np.cross(y, view), y, view]))
        s = 1.0
        t = nose_tip_along(scan, rot[:, 2]) - rot @ template_skin[tmpl_landmarks[30]]
        how = "scanner direction + nose tip"
        if abs(angles[1]) >= 90:
            how += f", turned {angles[1]:+.0f} deg about the view (the scan's up is not its +y)"
        elif any(angles):
            how += f", tilted {angles[0]:+.0f} deg back, {angles[1]:+.0f} sideways"
    s, rot, t = similarity_icp(template_skin[upper], scan, True, icp_iterations, s, rot, t,
                               tree=tree)
    return s, rot, t, how + " + ICP"


def tilted_start(template_skin: Points, tip_vertex: int, scan: Points, tree,
                 facing: np.ndarray) -> tuple[np.ndarray, tuple[float, float]]:
    """The start's rotation and its tilt (pitch, roll; degrees): `facing` (the template turned
    toward the scanner), or that tilted by one of START_TILTS_DEG where the skin, its nose tip
    on the scan's as the tilt would show it, then fits the scan closer by START_MARGIN after a
    short rigid ICP (trimmed mean distance; rigid, as with scale a wrong start shrank onto a
    patch and matched closer)."""
    some = np.arange(0, len(template_skin), max(1, len(template_skin) // START_VERTICES))
    scores = {}
    for angles in START_TILTS_DEG:
        rot = facing @ tilt(*angles)
        t = nose_tip_along(scan, rot[:, 2]) - rot @ template_skin[tip_vertex]
        fit = similarity_icp(template_skin[some], scan, False, START_ICP_ITERATIONS, 1.0, rot,
                             t, tree=tree)
        d, _ = tree.query(_apply(*fit, template_skin[some]))
        scores[angles] = float(d[d <= np.quantile(d, 0.8)].mean())
    best = min(scores, key=scores.get)
    if scores[best] > (1 - START_MARGIN) * scores[(0.0, 0.0)]:
        return facing, (0.0, 0.0)
    return facing @ tilt(*best), best


# --------------------------------------------------------------------------- non-rigid ICP


class _Membrane:
    """x = unknown positions (n, 3); stiffness on edge-vector change from the start shape."""

    def __init__(self, start: Points, edges: np.ndarray, edge_w: np.ndarray):
        import scipy.sparse as sp
        n, r = len(start), len(edges)
        m = sp.csr_matrix((np.tile([1.0, -1.0], r), (np.repeat(np.arange(r), 2), edges.ravel())),
                          (r, n))
        self.start = start
        self.lap = (m.T @ sp.diags(edge_w) @ m).tocsc()

    def solve(self, alpha: float, diag_w: np.ndarray, rhs_w: np.ndarray) -> Points:
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla
        lap = (alpha ** 2) * self.lap
        a = lap + sp.diags(diag_w)
        lu = spla.splu(a.tocsc(), permc_spec="COLAMD")
        return lu.solve(lap @ self.start + rhs_w)


class _Affine:
    """Amberg 2007: one 3x4 affine per vertex, stiffness ||(M (x) G) X||^2, gamma = 1."""

    def __init__(self, start: Points, edges: np.ndarray, edge_w: np.ndarray):
        import scipy.sparse as sp
        n, r = len(start), len(edges)
        m = sp.csr_matrix((np.tile([1.0, -1.0], r), (np.repeat(np.arange(r), 2), edges.ravel())),
                          (r, n))
        mg = sp.kron(sp.diags(np.sqrt(edge_w)) @ m, sp.eye(4)).tocsr()
        self.k = (mg.T @ mg).tocsc()
        self.vh = np.hstack([start, np.ones((n, 1))])
        self.n = n

    def solve(self, alpha: float, diag_w: np.ndarray, rhs_w: np.ndarray) -> Points:
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla
        n, vh = self.n, self.vh
        k = (alpha ** 2) * self.k
        blocks = diag_w[:, None, None] * vh[:, :, None] * vh[:, None, :]
        rows = np.repeat(np.arange(4 * n).reshape(n, 4), 4, axis=1).ravel()
        cols = np.tile(np.arange(4 * n).reshape(n, 4), (1, 4)).ravel()
        b = sp.csc_matrix((blocks.ravel(), (rows, cols)), (4 * n, 4 * n))
        a = k + b + sp.eye(4 * n) * 1e-9
        rhs = (vh[:, :, None] * rhs_w[:, None, :]).reshape(4 * n, 3)
        x = spla.splu(a.tocsc(), permc_spec="COLAMD").solve(rhs).reshape(n, 4, 3)
        return np.einsum("ij,ijk->ik", vh, x)


FIT_METHODS = {"Amberg 2007": _Affine, "membrane": _Membrane}


MIN_SEEN_PAST = 3   # scan points on a vertex's ray, all further, for it to stand in free space
RAY_POINTS = 8      # ... looked at, at most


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

    def __init__(self, scan: Points, scanner: np.ndarray, up: np.ndarray, tolerance: float,
                 reach: float, k: int = 24):
        from scipy.spatial import cKDTree
        rel = scan - scanner
        self.dist = np.linalg.norm(rel, axis=1)
        self.dirs = rel / self.dist[:, None]
        self.tree = cKDTree(self.dirs)
        self.scanner, self.up, self.tolerance, self.k = scanner, up, tolerance, k
        self.reach = reach
        spacing, _ = self.tree.query(self.dirs[:: max(1, len(scan) // 2000)], k=2)
        self.spacing = float(np.median(spacing[:, 1]))        # between rays, as directions
        self.radius = 1.5 * self.spacing                      # a ray's own scan points

    def tuck(self, x: Points, side: np.ndarray, interior: np.ndarray | None = None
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
        wide = int(np.clip(1.5 * np.pi * (self.reach / max(float(dist.mean()), 1e-9)
                                          / self.spacing) ** 2, self.k + 1, 16 * self.k))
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
            found = front.any(axis=1)                  # neighbours come nearest first
            pick[todo[found]] = rows[found, np.argmax(front[found], axis=1)]
        ids, pick = ids[pick >= 0], pick[pick >= 0]
        # Only next to an edge: the stiffness brings the rest of a strip along.
        close = np.linalg.norm(self.dirs[pick] - vdir[ids], axis=1) * dist[ids] <= self.reach
        ids, pick = ids[close], pick[close]
        reach = np.maximum(dist[ids], self.dist[pick])
        return ids, self.scanner + self.dirs[pick] * reach[:, None]


def landmark_patches(template: Points, start: Points, ids: np.ndarray, targets: Points,
                     weights: np.ndarray, rows: list[int], share: float, sigma_m: float,
                     among: np.ndarray | None = None
                     ) -> tuple[np.ndarray, Points, np.ndarray]:
    """Landmark terms `rows` of (ids (k,), targets (k, 3), weights (k,)) spread over the
    vertices about their own: `share` of each one's weight goes to the vertices `among` (n,)
    bool (None: all) within 2.5 sigma_m of it on the template (Gaussian weights), each to the
    landmark's target offset by where it lies from the landmark's vertex in `start`, so that
    they move as one piece. Returns the terms with the patches' rows appended.

    The fit spreads the jaw line's landmarks (iBUG 0-16, on the template's outline) over the
    outline about them: alone each pulled one vertex of the membrane's free edge, a cusp (up
    to 9.5 mm out of line on the demo, spikes along the chin in every frame). Spread over the
    skin as well, the demo's fidelity rose 0.6 dB but ICT's whole-mesh error 0.79 -> 1.08 mm
    (each landmark's 1.5 mm noise carried over a patch the scan saw).
    """
    eligible = np.ones(len(template), bool) if among is None else np.asarray(among, bool)
    add_ids, add_pos, add_w = [ids], [targets], [np.asarray(weights, np.float64).copy()]
    for r in rows:
        centre = ids[r]
        d = np.linalg.norm(template - template[centre], axis=1)
        near = np.flatnonzero((d < 2.5 * sigma_m) & (d > 0) & eligible)
        if not len(near):
            continue
        w = np.exp(-0.5 * (d[near] / sigma_m) ** 2)
        add_ids.append(near)
        add_pos.append(targets[r] + start[near] - start[centre])
        add_w.append(add_w[0][r] * share * w / w.sum())
        add_w[0][r] *= 1.0 - share
    return np.concatenate(add_ids), np.concatenate(add_pos), np.concatenate(add_w)


def lip_landmark_prior(given: Points, reference: Points, lateral: np.ndarray,
                       params: Params) -> Points:
    """The 20 given lip landmarks (iBUG 48-67, (20, 3)) with their independent errors reduced.

    Across the surface only the landmarks say where the lips' contours lie, and the landmark
    term follows them: on ICT, with 1.5 mm perturbations, the fitted lip landmarks kept all of
    theirs. Three priors on each landmark's displacement from `reference` (the same landmarks on
    the fit's start, so the priors bear on how the lips moved, not on their shape):
    * along each contour it is near its two neighbours' mean (lip_contour_smoothing; not the
      corners, where the contour turns);
    * it mirrors its left-right partner's about the head's midsagittal plane, `lateral` (3,)
      unit being that plane's normal (lip_symmetry; a midline point's sideways part shrinks);
    * each outer mouth corner moves with its inner one (lip_corner_pairing).
    Each moves the displacement its share of the way to the prior's prediction, less so the
    further that is: by 1 / (1 + (gap / lip_prior_tolerance_mm)^2), so a real departure (the
    demo's wide "aa" bends the inner contour by 8 mm between neighbours) is kept, not averaged.
    On ICT (seeds 0-2) the lip landmarks' mean error fell from about 1.3 to 0.85 mm.
    """
    d = given - reference
    at = {i: k for k, i in enumerate(LIP_LANDMARKS)}
    neighbours = np.empty_like(d)
    for loop in (OUTER_LIP, INNER_LIP):
        rows = [at[i] for i in loop]
        neighbours[rows] = 0.5 * (np.roll(d[rows], 1, axis=0) + np.roll(d[rows], -1, axis=0))
    partner_of = {48: 60, 60: 48, 54: 64, 64: 54}
    corners = np.isin(LIP_LANDMARKS, list(partner_of))
    mirror = d[[at[LIP_MIRROR[i]] for i in LIP_LANDMARKS]]
    mirrored = mirror - 2 * (mirror @ lateral)[:, None] * lateral
    partner = d[[at[partner_of.get(i, i)] for i in LIP_LANDMARKS]]
    tolerance = params.lip_prior_tolerance_mm * 1e-3
    out = d.copy()
    for share, prediction in ((np.where(corners, 0.0, params.lip_contour_smoothing), neighbours),
                              (np.full(len(d), params.lip_symmetry), mirrored),
                              (np.where(corners, params.lip_corner_pairing, 0.0), partner)):
        gap = prediction - d
        weight = share / (1 + (np.linalg.norm(gap, axis=1) / tolerance) ** 2)
        out += weight[:, None] * gap
    return reference + out


def lip_edge_height(landmark: np.ndarray, scan: Points, axes: tuple[np.ndarray, np.ndarray],
                    sign: float) -> float | None:
    """How far (metres, along the head's up axis, axes = (forward, up)) the edge of an open
    mouth's lip lies from a midline inner-lip `landmark`: the lowest (sign -1, the upper lip) or
    highest (sign +1, the lower lip) scan point in a column 3 mm wide and 5 mm deep about it,
    within 5 mm of it; None when fewer than 3 points lie there or the edge is more than
    EDGE_REACH_M away. On ICT's open visemes this edge was within 0.4 mm (upper) and 0.9 mm
    (lower) of the true iBUG 62 and 66, the given landmarks within 2.3."""
    fwd, up = axes
    side = np.cross(up, fwd)
    rel = scan - landmark
    band = ((np.abs(rel @ side) < 0.0015) & (np.abs(rel @ fwd) < 0.0025)
            & (np.abs(rel @ up) < 0.005))
    if band.sum() < 3:
        return None
    height = rel[band] @ up
    edge = float(height.max() if sign > 0 else height.min())
    # further than a landmark's error goes, the edge is something else's: the demo's TH
    # tongue, out between the lips, stood 4.8 mm above its lower lip's 66
    return edge if abs(edge) <= EDGE_REACH_M else None


def onto_scan(points: Points, scan: Points, scan_normals: np.ndarray, max_m: float,
              k: int = 4) -> tuple[Points, int]:
    """`points` (m, 3) moved along the scan's normal onto its local surface (the plane of the
    k nearest scan points), where all k lie within max_m and their normals agree (not across
    a crease or a fold).

    A landmark's error across the surface is one the scan can correct: left in, the landmark
    term held the lips off the scan by it (on ICT the fitted lip landmarks kept all of their
    1.5 mm perturbation, 0.6 mm of it along the normal). Returns (points, how many moved).
    """
    from scipy.spatial import cKDTree
    d, idx = cKDTree(scan).query(points, k=k)
    q = scan[idx].mean(axis=1)
    nq = scan_normals[idx].sum(axis=1)
    nq /= np.maximum(np.linalg.norm(nq, axis=1, keepdims=True), 1e-12)
    ok = (d.max(axis=1) < max_m) & ((scan_normals[idx] * nq[:, None]).sum(2).min(axis=1) > 0.7)
    out = points.copy()
    out[ok] -= ((points[ok] - q[ok]) * nq[ok]).sum(1, keepdims=True) * nq[ok]
    return out, int(ok.sum())


def loop_sides(loop_xyz: Points, axes: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(k,) +1 on the upper lip's arc of the inner-lip loop `loop_xyz` (k, 3) (in order), -1 on
    the lower lip's, 0 at the two corners (its vertices furthest left and right); axes
    (forward, up) of the head. By the loop's order, not by each vertex's height: a lower-lip
    rim vertex that stood up into the opening is still the lower lip's. Give it a loop whose
    lips are apart (the template's rest pose): in a fitted closed mouth the upper lip's rim,
    tucked in, can lie lower than the lower lip's, and the arcs were taken the wrong way
    round (the walk then went from the opening into the other lip)."""
    fwd, up = axes
    u = loop_xyz @ np.cross(up, fwd)
    i, j = sorted((int(np.argmin(u)), int(np.argmax(u))))
    side = np.zeros(len(loop_xyz))
    between = np.arange(i + 1, j)
    around = np.r_[np.arange(j + 1, len(loop_xyz)), np.arange(0, i)]
    if len(between) and len(around):
        higher = (loop_xyz[between] @ up).mean() > (loop_xyz[around] @ up).mean()
        side[between], side[around] = (1.0, -1.0) if higher else (-1.0, 1.0)
    return side


def lip_edges_in_view(scan: Points, scanner: np.ndarray, axes: tuple[np.ndarray, np.ndarray],
                      rim: Points, side: np.ndarray, spacing_rad: float, window: float,
                      jump: float, unit: float = 1.0) -> tuple[np.ndarray, Points]:
    """Where the scanner saw each lip's inner edge, for the rim vertices `rim` (m, 3) of the
    lip-opening loop: side (m,) +1 upper lip, -1 lower lip, 0 none (`loop_sides`); axes
    (forward, up) of the head; spacing_rad the scan's spacing as seen from the scanner.

    In the scanner's view a lip's edge over an open mouth is a depth discontinuity: the next
    sample past it lies on the teeth, the tongue or the back of the mouth, several millimetres
    further (the demo's TH: the upper lip's edge 497 mm from the scanner, the teeth next below
    it in the image 505, the cavity 555). Nothing else finds it: the teeth stand too close
    behind the lips for a depth threshold, and the given landmarks are eight points of a
    curved contour. For each rim vertex the scan points in its image column (about 3 mm wide)
    are walked from `window` out on its lip's own side toward the opening, from the first at
    the rim's depth (within 2 `jump`: on the lip, not already in the opening). Samples more
    than `jump` further than the lip's surface so far are passed over (a randomly sampled scan
    lets some of what lies behind a lip through); the lip ends where such samples alone fill a
    stretch of BEYOND_M, where no sample of it follows for GAP_M, or where the window holds no
    more of it (then the edge is its last sample in the vertex's own column, one spacing each
    side: the wide column's last one stands a millimetre or more into the opening where the
    edge slopes toward a corner). Something nearer in front of the lip (two samples more than
    `jump` nearer) ends the walk with no edge, and so does a lip that runs on to the window's
    end (a closed mouth's lips meet).
    Lengths in the caller's units, `unit` metres each (the module's constants are in metres).
    Returns (indices into rim with an edge, their edge points (t, 3)).
    """
    fwd, up = axes
    lateral = np.cross(up, fwd)
    rel, rim_rel = scan - scanner, rim - scanner
    dist, rim_dist = np.linalg.norm(rel, axis=1), np.linalg.norm(rim_rel, axis=1)
    ahead = np.maximum(-(rel @ fwd), 1e-12)          # the scanner looks along -forward
    rim_ahead = np.maximum(-(rim_rel @ fwd), 1e-12)
    ref = float(np.median(rim_ahead))                 # image plane at the rim's distance
    a, b = (rel @ lateral) / ahead * ref, (rel @ up) / ahead * ref
    ra, rb = (rim_rel @ lateral) / rim_ahead * ref, (rim_rel @ up) / rim_ahead * ref
    spacing = spacing_rad * ref
    # A column about 3 mm wide and a gap of 2 mm: on a randomly sampled scan a column one
    # spacing wide has gaps of 2.5 spacings every few points (on ICT the lower lip's walk
    # stopped 5-10 mm short of its edge), and a scan on a grid has its rows a spacing apart.
    half_width = max(COLUMN_HALF_WIDTH_M / unit, 1.5 * spacing)
    gap = max(GAP_M / unit, 2.5 * spacing)
    narrow, beyond = spacing, max(BEYOND_M / unit, spacing)
    near = np.flatnonzero((a > ra.min() - window) & (a < ra.max() + window)
                          & (b > rb.min() - window) & (b < rb.max() + window))
    a, b, dist = a[near], b[near], dist[near]
    found, points = [], []
    for j in np.flatnonzero(side != 0):
        along = a - ra[j]
        rise_all = -side[j] * (b - rb[j])               # toward the opening
        col = np.flatnonzero((np.abs(along) < half_width) & (np.abs(rise_all) < window))
        if len(col) < 4:
            continue
        col = col[np.argsort(rise_all[col])]          # from the lip's own side
        rise = rise_all[col]
        on_lip = np.flatnonzero(np.abs(dist[col] - rim_dist[j]) <= 2 * jump)
        if len(on_lip) == 0 or rise[on_lip[0]] > rise[0] + window / 2:
            continue                # the window starts in the opening, not on the lip
        first = int(on_lip[0])
        surface, last, edge, nearer, deeper = dist[col[first]], first, -1, 0, 0
        front = [first]
        for k in range(first + 1, len(col)):
            d = dist[col[k]]
            if d > surface + jump:
                # seen past the lip, or a sample of something behind it that the lip's own
                # sampling let through: past, once they alone fill a stretch of `beyond`
                deeper += 1
                if deeper >= 2 and rise[k] - rise[last] >= beyond:
                    edge = last
                    break
                continue
            if d < surface - jump:
                nearer += 1         # two in a row: something in front of the lip
                if nearer == 2:
                    break
                continue
            nearer = deeper = 0
            if rise[k] - rise[last] > gap:
                edge = last
                break
            surface, last = 0.5 * (surface + d), k
            front.append(k)
        else:
            if window - rise[last] > gap:
                edge = last         # the rest of the window holds no more of the lip
        if edge <= first:
            continue
        front = np.array(front)
        own = front[np.abs(along[col[front]]) < narrow]
        if len(own):
            edge = int(own[-1])
        found.append(j)
        points.append(scan[near[col[edge]]])
    return np.array(found, np.int64), np.array(points, np.float64).reshape(-1, 3)


def nonrigid_icp(start: Points, faces: Faces, scan: Points, scan_normals: np.ndarray,
                 scan_is_border: np.ndarray, landmark_ids: np.ndarray, landmark_pos: Points,
                 landmark_w: np.ndarray, lip_weight: np.ndarray, params: Params,
                 scale_m: float, mouth_loop: np.ndarray | None = None,
                 head_axes: tuple[np.ndarray, np.ndarray] | None = None,
                 scanner_m: np.ndarray | None = None, inner_lip_m: Points | None = None,
                 rim_side: np.ndarray | None = None) -> tuple[Points, list[dict]]:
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
        raise InputError(f"fit: unknown method {params.method!r}; methods are {sorted(FIT_METHODS)}")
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
    rng = np.random.default_rng(0)
    usable = np.where(~scan_is_border)[0]
    rev = np.sort(rng.choice(usable, size=min(params.reverse_points, len(usable)), replace=False))
    track_mouth = mouth_loop is not None and head_axes is not None and len(mouth_loop) > 2
    inmouth = np.zeros(len(p), bool)
    given_mouth = np.zeros(len(p), bool)
    if track_mouth:
        # scan points near the mouth: the only candidates for the interior
        mc = x0[mouth_loop].mean(axis=0)
        near_mouth = np.linalg.norm(p - mc, axis=1) < 0.045 / scale_m
        if inner_lip_m is not None:
            cand = np.where(near_mouth)[0]
            given_mouth[cand[mouth_interior_points(p[cand] * scale_m + c, inner_lip_m,
                                                   *head_axes)]] = True
    cos_max = np.cos(np.radians(params.max_normal_angle_deg))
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
        free = FreeSpace(p, (np.asarray(scanner_m, np.float64) - c) / scale_m, up,
                         params.free_space_mm * 1e-3 / scale_m,
                         params.free_space_reach_mm * 1e-3 / scale_m)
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
        thr = (params.max_distance_mm + (params.final_distance_mm - params.max_distance_mm) * frac)
        thr = thr * 1e-3 / scale_m
        for it in range(params.iterations_per_step):
            vn = vertex_normals(x, faces)
            if track_mouth and it == 0:
                # once per stiffness step: within one the loop moves a fraction of a millimetre
                cand = np.where(near_mouth)[0]
                inmouth[:] = given_mouth
                inmouth[cand[mouth_interior_points(p[cand] * scale_m, x[mouth_loop] * scale_m,
                                                   *head_axes)]] = True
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
            ok = (d < thr) & ~brd & ((vn * nq).sum(1) > cos_max)
            if track_mouth:
                ok &= ~(inmouth[idx_k].any(axis=1) if kq > 1 else inmouth[idx])
            # point-to-plane target: the vertex moves onto the scan's tangent plane
            target = x + ((q - x) * nq).sum(1, keepdims=True) * nq
            target = (1 - params.point_to_point) * target + params.point_to_point * q
            # (not at the lips: the lip opening is a scan border the lips must reach)
            near_border = fade[idx] if kq == 1 else fade[idx_k].min(axis=1)
            diag = ok * np.maximum(near_border, lip_weight > 0)
            rhs = target * diag[:, None]
            # reverse term: scan points pull their nearest template vertex
            vtree = cKDTree(x)
            dr, vi = vtree.query(p[rev])
            okr = (dr < thr) & ~t_border[vi] & ((vn[vi] * scan_normals[rev]).sum(1) > cos_max)
            if params.reverse_lips_only:
                okr = okr & (lip_weight[vi] > 0)
            if track_mouth:
                okr &= ~inmouth[rev]
            wr = params.reverse_weight * okr * (n / len(rev))
            np.add.at(diag, vi, wr)
            np.add.at(rhs, vi, wr[:, None] * p[rev])
            tucked = 0
            if free is not None:
                # replaces the vertex's data and reverse terms: what they matched lies beyond it
                ids_fs, target_fs = free.tuck(x[lips], lip_side, inmouth if track_mouth else None)
                w_fs = params.free_space_weight
                diag[lips[ids_fs]] = w_fs
                rhs[lips[ids_fs]] = w_fs * target_fs
                tucked = len(ids_fs)
            if rim_side is not None:
                if it == 0:     # once per stiffness step, as the interior above
                    rim_ids, rim_edge = lip_edges_in_view(
                        p, free.scanner, head_axes, x[mouth_loop], rim_side, free.spacing,
                        params.rim_edge_window_mm * 1e-3 / scale_m,
                        params.rim_edge_jump_mm * 1e-3 / scale_m, scale_m)
                diag[mouth_loop[rim_ids]] += params.rim_edge_weight
                rhs[mouth_loop[rim_ids]] += params.rim_edge_weight * rim_edge
                on_edge = len(rim_ids)
            # landmarks
            np.add.at(diag, landmark_ids, params.landmark_weight * landmark_w)
            np.add.at(rhs, landmark_ids, params.landmark_weight * landmark_w[:, None] * lm_pos)
            x = model.solve(alpha, diag + 1e-8, rhs)
        log.append({"stiffness": alpha, "matched": int(ok.sum()), "tucked": tucked,
                    "rim_on_edge": on_edge,
                    "mean_distance_mm": float(d[ok].mean() * scale_m * 1e3) if ok.any() else None})
    return x * scale_m + c, log


# --------------------------------------------------------------------------- the jaw's start


def harmonic_weights(n: int, faces: Faces, zero: np.ndarray, one: np.ndarray) -> np.ndarray:
    """(n,) in [0, 1]: the harmonic function on the mesh's edge graph that is 0 on the vertex
    ids `zero`, 1 on `one` and smooth elsewhere (a uniform-Laplacian Dirichlet problem)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla
    e = edges_of(faces)
    adj = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                        (n, n)).tocsr()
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


def jaw_weights(tmpl: Points, faces: Faces, lm_skin: np.ndarray, loop: np.ndarray,
                regions: Regions) -> np.ndarray:
    """(n,) in [0, 1]: how much each skin vertex of the template follows the jaw.

    1 on the lower half of the inner-lip loop (between iBUG 60 and 64, through 66), on the
    chin's patch and below the chin; 0 on the upper half and the upper face; harmonic between,
    so the mouth corners and cheeks take a share and nothing tears at the corners.
    """
    from visemesh.registration.interior import regions as interior_regions
    lm = np.maximum(lm_skin, 0)
    pos = {k: int(np.argmin(np.linalg.norm(tmpl[loop] - tmpl[lm[k]], axis=1)))
           for k in (60, 64, 66)}
    a, b = sorted((pos[60], pos[64]))
    arc = np.arange(a + 1, b)
    other = np.r_[np.arange(b + 1, len(loop)), np.arange(0, a)]
    lower_arc, upper_arc = (arc, other) if a < pos[66] < b else (other, arc)
    _, chin = interior_regions(tmpl, np.full(len(tmpl), SKIN), lm)
    up = tmpl[lm[27]] - tmpl[lm[8]]
    up /= np.linalg.norm(up)
    below_chin = (tmpl - tmpl[lm[8]]) @ up < 0
    one = np.unique(np.r_[loop[lower_arc], np.where(chin | below_chin)[0]])
    zero = np.unique(np.r_[loop[upper_arc], np.where(regions.upper)[0]])
    return harmonic_weights(len(tmpl), faces, zero, np.setdiff1d(one, zero))


def open_jaw(start: Points, tmpl: Points, faces: Faces, lm_skin: np.ndarray,
             loop: np.ndarray, regions: Regions, scan: Points, scan_normals: np.ndarray,
             lower_inner_lip: np.ndarray | None = None) -> tuple[Points, float]:
    """The neutral fit `start` (n, 3) (already aligned on this viseme's upper face) with its
    jaw turned, applied by `jaw_weights`: the hinge angle that takes the start's lower inner-lip
    midpoint (iBUG 66) nearest to `lower_inner_lip` (3,) where the scan's profile found it
    (lip_features), else the angle that lays the chin's patch onto the scan (point-to-plane on
    the 4 nearest scan points; a smooth chin lets it slide, and it found 2.8 of about 10 deg on
    ICT's "aa"). The fit then starts from an open mouth on open visemes: starting closed, the
    lips slid under the open mouth's skin (on ICT's "aa" the lower inner lip stayed 18 mm too
    high). Returns (vertices (n, 3), angle in degrees)."""
    from visemesh.registration.interior import _hinge, jaw_angle, jaw_pivot, regions as interior_regions
    lm = np.maximum(lm_skin, 0)
    s_r, r_r, _ = umeyama(tmpl[regions.upper], start[regions.upper])
    pivot, side = jaw_pivot(start, lm, s_r, r_r)
    if lower_inner_lip is not None:
        # the opening's bottom edge found on the scan (lip_features): the angle that takes the
        # start's lower inner-lip midpoint (iBUG 66) nearest to it
        target = np.asarray(lower_inner_lip, np.float64)[None]
        theta = jaw_angle(start[[lm[66]]], lambda x: np.linalg.norm(x - target, axis=1),
                          pivot, side)
    else:
        from scipy.spatial import cKDTree
        _, chin = interior_regions(tmpl, np.full(len(tmpl), SKIN), lm)
        tree = cKDTree(scan)

        def distance_to_scan(x):
            _, idx = tree.query(x, k=4)
            q = scan[idx].mean(axis=1)
            nq = scan_normals[idx].sum(axis=1)
            nq /= np.maximum(np.linalg.norm(nq, axis=1, keepdims=True), 1e-12)
            return np.abs(((x - q) * nq).sum(1)) + 0.1 * np.linalg.norm(x - q, axis=1)

        theta = jaw_angle(start[chin], distance_to_scan, pivot, side)
    w = jaw_weights(tmpl, faces, lm_skin, loop, regions)
    moved = _hinge(theta, pivot, side)(start)
    return start + w[:, None] * (moved - start), float(np.degrees(theta))


def stretch_to_corners(start: Points, lm_skin: np.ndarray, regions: Regions,
                       right: np.ndarray, left: np.ndarray,
                       axes: tuple[np.ndarray, np.ndarray]) -> tuple[Points, float]:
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
    stretched = (0.5 * (found_right + found_left)
                 + (u - 0.5 * (start_right + start_left)) * factor)
    w = regions.lips * regions.lips * (3 - 2 * regions.lips)
    return start + (w * (stretched - u))[:, None] * lateral, round(float(factor), 4)


# --------------------------------------------------------------------------- one viseme


def skin_submesh(template: dict) -> tuple[np.ndarray, np.ndarray]:
    """(skin vertex ids (k,), skin faces (f, 3) renumbered into those ids)."""
    part = template["part"]
    ids = np.where(part == SKIN)[0]
    faces = template["faces"]
    keep = np.all(part[faces] == SKIN, axis=1)
    remap = -np.ones(len(part), np.int64)
    remap[ids] = np.arange(len(ids))
    return ids, remap[faces[keep]]


def skin_mouth_loop(template: dict, ids: np.ndarray) -> np.ndarray | None:
    """The template's inner-lip loop as indices into the skin vertices `ids`, or None."""
    loop = template.get("mouth_loop")
    if loop is None or len(loop) < 3:
        return None
    remap = -np.ones(len(template["part"]), np.int64)
    remap[ids] = np.arange(len(ids))
    out = remap[np.asarray(loop, np.int64)]
    return out if np.all(out >= 0) else None


def fit_skin(template: dict, scan: Points, scan_normals: np.ndarray,
             scan_landmarks: dict[int, np.ndarray], scanner_m: np.ndarray,
             neutral: Points | None, params: Params) -> tuple[Points, dict]:
    """Fit the template's skin to one scan.

    template       : template.npz arrays (vertices metres, faces, part, landmarks).
    scan           : (N, 3) metres; scan_normals (N, 3) unit, pointing out of the face.
    scan_landmarks : {ibug index: (3,) metres} on the scan, any subset (may be empty).
    neutral        : (n, 3) the neutral viseme's fitted vertices, or None for the neutral.
    Returns (skin vertices (k, 3) float64 in the scan's frame, report dict).
    """
    _check_points(scan, "clean_scan")
    if len(scan) < params.min_scan_points:
        raise InputError(f"clean_scan: {len(scan)} points, at least {params.min_scan_points} "
                         f"needed for a fit; rescan or lower fit.min_scan_points")
    t0 = time.perf_counter()
    ids, faces = skin_submesh(template)
    lm_all = np.asarray(template["landmarks"])
    remap = -np.ones(len(template["part"]), np.int64)
    remap[ids] = np.arange(len(ids))
    lm_skin = np.where(lm_all >= 0, remap[np.maximum(lm_all, 0)], -1)
    tmpl = np.asarray(template["vertices"], np.float64)[ids]
    regions = template_regions(tmpl, np.maximum(lm_skin, 0), params.lip_radius_mm * 1e-3)
    report: dict = {}
    lips_complete = all(i in scan_landmarks for i in LIP_LANDMARKS)
    if neutral is None:
        # Without the 20 lip landmarks the scan's profiles place the lips, and they need the
        # start the scan's own geometry gives: from ICT's eye and nose landmarks alone the
        # start sat 10 mm low (ICT's nose tip is not the template's), no profile found the
        # lips, and they ended 14 mm off (4.6 from the geometry's start; 3.8 with no
        # landmarks at all). The landmarks' start is kept where the geometry's is far from
        # them: that is the geometry losing the head.
        s, rot, t, how = initial_alignment(tmpl, lm_skin, scan,
                                           scan_landmarks if lips_complete else {}, scanner_m,
                                           regions.upper, params.icp_iterations)
        stable = [i for i in STABLE_LANDMARKS if i in scan_landmarks and lm_skin[i] >= 0]
        if not lips_complete and len(stable) >= 4:
            given = np.array([scan_landmarks[i] for i in stable])
            apart = np.sqrt(np.mean(np.sum(
                (_apply(s, rot, t, tmpl[lm_skin[stable]]) - given) ** 2, axis=1)))
            if apart > STABLE_APART_M:
                s, rot, t, how = initial_alignment(tmpl, lm_skin, scan, scan_landmarks,
                                                   scanner_m, regions.upper,
                                                   params.icp_iterations)
                how += f" (the scan's geometry put them {apart * 1e3:.0f} mm off)"
        start = _apply(s, rot, t, tmpl)
    else:
        base = np.asarray(neutral, np.float64)[ids]
        stable = [i for i in STABLE_LANDMARKS if i in scan_landmarks and lm_skin[i] >= 0]
        s, rot, t = 1.0, np.eye(3), np.zeros(3)
        how = "from the neutral fit"
        if len(stable) >= 4:
            s, rot, t = umeyama(base[lm_skin[stable]],
                                np.array([scan_landmarks[i] for i in stable]), False)
            how += f", landmarks ({len(stable)} stable)"
        s, rot, t = similarity_icp(base[regions.upper], scan, False, params.icp_iterations,
                                   s, rot, t)
        how += " + rigid ICP on the upper face"
        start = _apply(s, rot, t, base)
    found_ids, found_pos, found = np.zeros(0, np.int64), np.zeros((0, 3)), {}
    # the head's axes from the upper face, which the jaw's turn below leaves where it is
    axes = head_axes(tmpl, start, regions.upper)
    if params.profile_landmarks and not lips_complete:
        from visemesh.registration.lip_features import scan_lip_landmarks, template_features
        window = params.profile_window_mm * 1e-3
        lm0 = np.maximum(lm_skin, 0)
        feats = template_features(tmpl, faces, lm0, window)
        # (not on the neutral: the template's corners are not the person's, and the rest of
        # the visemes start from the neutral's)
        found_ids, found_pos, found = scan_lip_landmarks(
            scan, start, lm0, feats, *axes, window,
            stretch_columns=neutral is not None and params.corner_stretch)
        # a lip landmark given wins over the profile's (a sparse set: corners and midpoints)
        given_lips = [i for i in LIP_LANDMARKS if i in scan_landmarks]
        keep = ~np.isin(found_ids, lm0[given_lips])
        found_ids, found_pos = found_ids[keep], found_pos[keep]
        found = {k: p for k, p in found.items() if k not in {f"ibug_{i}" for i in given_lips}}
        report["profile_landmarks"] = {k: [round(float(c), 6) for c in p]
                                       for k, p in found.items()}
    loop = skin_mouth_loop(template, ids)
    if neutral is not None and params.jaw_start and loop is not None \
            and (params.jaw_start_with_landmarks or not lips_complete):
        # Started closed, the lower lip's rows next to the opening can find the upper teeth
        # nearer than their own lip (the demo's E: 3.7 mm up on them, 0.5 with this turn).
        # The turn goes to the lower inner-lip midpoint the profile found (the opening's
        # bottom or the meeting line), else, and always when lip landmarks are given (they
        # pull the lips open themselves), to the chin's surface.
        target = None if 66 in scan_landmarks else found.get("ibug_66")
        start, report["jaw_start_deg"] = open_jaw(start, tmpl, faces, lm_skin, loop,
                                                  regions, scan, scan_normals, target)
        how += (f", jaw turned {report['jaw_start_deg']:.1f} deg to the scan's "
                f"{'lower inner lip' if target is not None else 'chin'}")
    if neutral is not None and params.corner_stretch and "ibug_48" in found \
            and "ibug_54" in found:
        start, report["corner_stretch"] = stretch_to_corners(
            start, lm_skin, regions, found["ibug_48"], found["ibug_54"], axes)
        how += ", lips stretched sideways to the corners found"
    report["alignment"] = {"method": how, "scale": s, "rotation": rot.tolist(),
                           "translation_m": t.tolist()}
    t1 = time.perf_counter()
    known = sorted(i for i in scan_landmarks if 0 <= i < 68 and lm_skin[i] >= 0)
    lm_ids = np.r_[np.array([lm_skin[i] for i in known], np.int64), found_ids]
    lm_pos = np.r_[np.array([scan_landmarks[i] for i in known]).reshape(-1, 3), found_pos]
    lm_w = np.r_[np.ones(len(known)), np.full(len(found_ids), params.profile_weight)]
    jaw_rows = [r for r, i in enumerate(known) if i in JAW_LANDMARKS]
    if jaw_rows and params.jaw_patch_share > 0 and params.jaw_patch_sigma_mm > 0:
        lm_ids, lm_pos, lm_w = landmark_patches(tmpl, start, lm_ids, lm_pos, lm_w, jaw_rows,
                                                params.jaw_patch_share,
                                                params.jaw_patch_sigma_mm * 1e-3,
                                                boundary_vertices(faces, len(tmpl)))
    border = scan_border(scan, params.border_neighbours, scan_normals)
    if all(i in known for i in LIP_LANDMARKS):
        rows = [known.index(i) for i in LIP_LANDMARKS]
        lateral = np.cross(axes[1], axes[0])
        prior = lip_landmark_prior(lm_pos[rows], start[lm_skin[list(LIP_LANDMARKS)]],
                                   lateral / np.linalg.norm(lateral), params)
        report["lip_landmark_prior_mean_mm"] = round(
            float(np.linalg.norm(prior - lm_pos[rows], axis=1).mean() * 1e3), 3)
        lm_pos[rows] = prior

    def opening(i: int) -> float:
        """How far apart the given inner-lip landmark i and its partner across the mouth are
        (0 for a landmark with no partner given)."""
        pair = ACROSS_OPENING.get(i)
        return float(np.linalg.norm(scan_landmarks[i] - scan_landmarks[pair])) \
            if pair in scan_landmarks else 0.0

    if params.lip_edge_share > 0:
        moved = {}
        for i, sign in ((62, -1.0), (66, 1.0)):
            if i in known and opening(i) > params.lip_edge_opening_mm * 1e-3:
                row = known.index(i)
                edge = lip_edge_height(lm_pos[row], scan, axes, sign)
                if edge is not None:
                    lm_pos[row] += params.lip_edge_share * edge * axes[1]
                    moved[str(i)] = round(float(edge * 1e3), 3)
        report["lip_edge_mm"] = moved
    if params.landmarks_onto_scan_mm > 0 and len(known):
        # not the inner lip's where the lips meet: there they lie in the crease between the
        # lips, behind the scan's nearest surface (on the edge of an open mouth they do not)
        apart = params.lips_apart_mm * 1e-3
        on_surface = np.flatnonzero([i not in INNER_LIP or opening(i) > apart for i in known])
        lm_pos[on_surface], report["landmarks_onto_scan"] = onto_scan(
            lm_pos[on_surface], scan, scan_normals, params.landmarks_onto_scan_mm * 1e-3)
    inner = np.array([scan_landmarks[i] for i in INNER_LIP]) \
        if all(i in scan_landmarks for i in INNER_LIP) else None
    fitted, steps = nonrigid_icp(start, faces, scan, scan_normals, border, lm_ids, lm_pos, lm_w,
                                 regions.lips, params, scale_m=0.1, mouth_loop=loop,
                                 head_axes=axes, inner_lip_m=inner,
                                 # the neutral's mouth is closed: nothing to see past there
                                 scanner_m=None if neutral is None else scanner_m,
                                 # which lip each rim vertex is on: the template's rest pose
                                 # has its lips apart (a fitted closed mouth may not)
                                 rim_side=None if loop is None
                                 else loop_sides(tmpl[loop], TEMPLATE_AXES))
    t2 = time.perf_counter()
    report["steps"] = steps
    log.info("align %.2f s, non-rigid %.2f s", t1 - t0, t2 - t1)
    report["scan_border_points"] = int(border.sum())
    return fitted, report


def read_landmarks(path: Path | None) -> dict[int, np.ndarray]:
    """{ibug index: (3,) metres} from a landmarks.json (empty when the file or points are)."""
    if path is None:
        return {}
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        pts = data.get("points", {}) or {}
        if data.get("scheme", "ibug68") != "ibug68":
            raise ValueError(f"scheme {data.get('scheme')!r}")
        out = {int(k): np.asarray(v, np.float64).reshape(3) for k, v in pts.items()}
    except (OSError, ValueError, TypeError, AttributeError) as exc:
        raise InputError(f"{path}: cannot read landmarks ({exc}); expected "
                         f'{{"scheme": "ibug68", "points": {{"48": [x, y, z], ...}}}}') from None
    return {k: v for k, v in out.items() if 0 <= k < 68 and np.all(np.isfinite(v))}


def fit_errors(scan: Points, vertices: Points, faces: Faces, lip_vertices: np.ndarray,
               interior: np.ndarray | None = None,
               interior_surface: tuple[Points, Faces] | None = None) -> tuple[dict, np.ndarray]:
    """Scan-to-surface distances in mm over the face and over the lips (scan points whose
    closest mesh point is nearest to a lip-region vertex).

    interior (N,) bool marks the scan points seen through the mouth opening (teeth, tongue,
    cavity: `mouth_interior_points`): the skin does not model them, so they are measured apart,
    against `interior_surface` (vertices, faces) of the placed interior parts when given.

    Left out, and counted: points beyond 10 mm (hair, neck, the mouth's inside), and points
    beyond the template's rim: their closest mesh point lies on the mesh border (the outline or
    the lip opening) and they are off to the side of it rather than in front of or behind the
    surface (offset more than 45 degrees from the normal). Those measure where the template
    ends, not how well it fits. Returns (errors dict, distance (N,) metres)."""
    from scipy.spatial import cKDTree
    d, closest = closest_points_on_mesh(scan, vertices, faces)
    _, near_v = cKDTree(vertices).query(closest)
    rim = boundary_vertices(faces, len(vertices))
    vn = vertex_normals(vertices, faces)
    off = scan - closest
    along = np.abs((off * vn[near_v]).sum(1))
    beyond = rim[near_v] & (along < np.cos(np.radians(45.0)) * d) & (d > 2e-4)
    inside = np.zeros(len(scan), bool) if interior is None else np.asarray(interior, bool)
    covered = (d < 0.010) & ~beyond & ~inside
    lips = covered & lip_vertices[near_v]

    def stats(x):
        x = x * 1e3
        return ({"mean_mm": round(float(x.mean()), 4), "p95_mm": round(float(np.percentile(x, 95)), 4),
                 "max_mm": round(float(x.max()), 4), "points": int(len(x))} if len(x) else None)
    out = {"face": stats(d[covered]), "lips": stats(d[lips]),
           "uncovered_points": int((d >= 0.010).sum()),
           "beyond_rim_points": int((beyond & (d < 0.010) & ~inside).sum()),
           "mouth_interior_points": int(inside.sum())}
    if interior_surface is not None and inside.any() and len(interior_surface[1]):
        di, _ = closest_points_on_mesh(scan[inside], *interior_surface)
        out["mouth_interior"] = stats(di)
    return out, d


def collapsed_fraction(start: Points, fitted: Points, faces: Faces) -> float:
    def area(v):
        return np.linalg.norm(np.cross(v[faces[:, 1]] - v[faces[:, 0]],
                                       v[faces[:, 2]] - v[faces[:, 0]]), axis=1)
    return float(np.mean(area(fitted) < 0.1 * area(start)))


def error_png(path: Path, vertices: Points, faces: Faces, vertex_error_mm: np.ndarray,
              title: str) -> None:
    """Front view of the mesh coloured by error (mm), deterministic bytes (no metadata)."""
    fig = figure(4, 4.6)
    ax = fig.subplots()
    tpc = ax.tripcolor(vertices[:, 0] * 1e3, vertices[:, 1] * 1e3, faces,
                       np.clip(vertex_error_mm, 0, 3), shading="gouraud", cmap="magma",
                       vmin=0, vmax=3)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("x mm")
    fig.colorbar(tpc, ax=ax, label="scan distance, mm (clipped at 3)")
    save_png(fig, path)


def fit_viseme(template: dict, scan: Points, scan_normals: np.ndarray,
               scan_landmarks: dict[int, np.ndarray], scanner_m: np.ndarray,
               neutral: Points | None, params: Params, label: str = "fit"):
    """Fit one viseme: skin, then interior. Returns (vertices (n, 3) float64, report,
    per-vertex error mm (n,) for the error map)."""
    from scipy.spatial import cKDTree
    from visemesh.registration.interior import place_interior
    skin, report = fit_skin(template, scan, scan_normals, scan_landmarks, scanner_m, neutral,
                            params)
    ids, faces = skin_submesh(template)
    start = np.asarray(template["vertices"], np.float64)[ids] if neutral is None \
        else np.asarray(neutral, np.float64)[ids]
    full = np.asarray(template["vertices"], np.float64).copy()
    full[ids] = skin
    full, interior = place_interior(template, full, template.get("mouth_loop"), scan=scan,
                                    scanner_m=scanner_m, reference=neutral)
    tmpl_skin = np.asarray(template["vertices"], np.float64)[ids]
    lm = np.asarray(template["landmarks"])
    remap = -np.ones(len(template["part"]), np.int64)
    remap[ids] = np.arange(len(ids))
    regions = template_regions(tmpl_skin, np.maximum(remap[np.maximum(lm, 0)], 0),
                               params.lip_radius_mm * 1e-3)
    loop = skin_mouth_loop(template, ids)
    inside = None
    inner = None
    if loop is not None:
        upper_t = regions.upper
        inside = mouth_interior_points(scan, skin[loop], *head_axes(tmpl_skin, skin, upper_t))
        part = np.asarray(template["part"])
        f_all = np.asarray(template["faces"])
        inner = (full, f_all[part[f_all].max(axis=1) > SKIN])
    errors, d = fit_errors(scan, skin, faces, regions.lip_eval, inside, inner)
    uncovered = errors["uncovered_points"] / len(scan)
    if errors["face"] is None or errors["face"]["mean_mm"] > 2.0 or uncovered > 0.6:
        raise InputError(f"{label}: the fit diverged (mean scan distance "
                         f"{errors['face']['mean_mm'] if errors['face'] else 'n/a'} mm over the "
                         f"face, {uncovered:.0%} of the scan farther than 10 mm); check that the "
                         f"scan is a frontal face in metres, or give landmarks")
    collapsed = collapsed_fraction(start, skin, faces)
    on_skin = (d < 0.010) if inside is None else (d < 0.010) & ~inside
    _, vi = cKDTree(skin).query(scan[on_skin])
    verr = np.zeros(len(skin))
    np.maximum.at(verr, vi, d[on_skin] * 1e3)
    report.update({"errors": errors, "collapsed_triangles": collapsed, "interior": interior,
                   "landmarks_used": sorted(int(k) for k in scan_landmarks)})
    return full, report, verr, faces, skin


def run(ctx: StageContext, params: Params) -> None:
    scan = read_ply(ctx.input("clean_scan"))
    if scan.normals is None:
        raise InputError(f"{ctx.input('clean_scan')}: no normals; run cleanup first")
    with np.load(ctx.input("template"), allow_pickle=False) as z:
        template = {k: z[k] for k in z.files}
    lms = read_landmarks(ctx.input("landmarks"))
    from stages.cleanup import scanner_position
    scanner_m = scanner_position(ctx.input("scanner"))
    neutral_path = ctx.input("neutral")
    neutral = None
    if neutral_path is not None:
        with np.load(neutral_path, allow_pickle=False) as z:
            neutral = z["vertices"].astype(np.float64)
    label = f"fit[{ctx.item}]" if ctx.item else "fit"
    full, report, verr, faces, skin = fit_viseme(template, scan.points, scan.normals.astype(float),
                                                 lms, scanner_m, neutral, params, label)
    report["landmark_source"] = (
        "capture landmarks.json (session, scanner or photos)" if lms else
        "the scan's profile (lip_features): " + ", ".join(sorted(report["profile_landmarks"]))
        if report.get("profile_landmarks") else "none: geometry only")
    report["viseme"] = ctx.item
    report["reference"] = "template" if neutral is None else "fit[neutral]"
    from visemesh.formats import write_npz
    write_npz(ctx.output("fitted"), {"vertices": full.astype(np.float32),
                                     "faces": template["faces"], "part": template["part"],
                                     "landmarks": template["landmarks"]})
    lm = template["landmarks"]
    write_json(ctx.output("landmarks_out"), {"scheme": "ibug68", "points": {
        str(i): [round(float(c), 7) for c in full[lm[i]]] for i in range(68) if lm[i] >= 0}})
    write_json(ctx.output("report"), report)
    error_png(ctx.output("error_map"), skin, faces, verr,
              f"{label}: mean {report['errors']['face']['mean_mm']:.2f} mm, lips p95 "
              f"{(report['errors']['lips'] or {}).get('p95_mm', float('nan')):.2f} mm")
    ctx.log.info("mean %.3f mm over the face", report["errors"]["face"]["mean_mm"])


STAGE = Stage(name="fit", version=VERSION, params=Params, over="visemes", run=run,
              inputs={"clean_scan": "cleanup.clean_scan", "template": "template.template",
                      "landmarks": "capture.landmarks", "scanner": "capture.scanner",
                      "neutral": "fit[neutral].fitted"},
              outputs={"fitted": "fitted.npz", "report": "fit.json", "error_map": "fit_error.png",
                       "landmarks_out": "landmarks.json"},
              publish={"landmarks_out": "meshes/{viseme}.landmarks.json",
                       "error_map": "reports/fit_error_{viseme}.png",
                       "report": "reports/fit_{viseme}.json"},
              tools=("scipy",))
