"""One viseme's fit: the template's skin onto the scan (`fit_skin`), then the interior.

`fit_skin` chains the rigid start (`visemesh.registration.rigid`), the jaw's start
(`visemesh.registration.jaw`), the landmarks from the scan's geometry when none are given
(`visemesh.registration.lip_features`), the landmark constraints
(`visemesh.registration.lips`) and the non-rigid ICP (`visemesh.registration.nonrigid`);
`fit_viseme` places the interior (`visemesh.registration.interior`) and measures the fit
(`visemesh.registration.report`). The method is described in stages/fit.py's docstring.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from pipeline import InputError
from visemesh.formats import Points
from visemesh.geometry.mesh import boundary_vertices, umeyama
from visemesh.registration.face_region import FaceRegion, find_face
from visemesh.registration.generic_face import SKIN
from visemesh.registration.interior import place_interior
from visemesh.registration.jaw import open_jaw, stretch_to_corners
from visemesh.registration.lip_features import scan_lip_landmarks, template_features
from visemesh.registration.lips import (
    landmark_patches,
    lip_edge_height,
    lip_landmark_prior,
    loop_sides,
    onto_scan,
)
from visemesh.registration.mouth_view import mouth_interior_points
from visemesh.registration.nonrigid import nonrigid_icp, scan_border
from visemesh.registration.params import Params
from visemesh.registration.regions import (
    ACROSS_OPENING,
    INNER_LIP,
    JAW_LANDMARKS,
    LIP_LANDMARKS,
    STABLE_LANDMARKS,
    TEMPLATE_AXES,
    skin_mouth_loop,
    skin_submesh,
    template_regions,
)
from visemesh.registration.report import collapsed_fraction, fit_errors
from visemesh.registration.rigid import (
    apply_similarity,
    initial_alignment,
    similarity_icp,
    upper_face_axes,
)

# `fit_skin` works on arrays and has no ctx: it logs its timings here
log = logging.getLogger(__name__)

STABLE_APART_M = 0.02  # the scan's geometry lost the head where its start puts the given
# brow, eye and nose landmarks this far off (rms)


def _check_points(points: np.ndarray, name: str) -> None:
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise InputError(f"{name}: points must be finite (n, 3), got {points.shape}")


def fit_skin(
    template: dict,
    scan: Points,
    scan_normals: np.ndarray,
    scan_landmarks: dict[int, np.ndarray],
    scanner_m: np.ndarray,
    neutral: Points | None,
    params: Params,
) -> tuple[Points, dict]:
    """Fit the template's skin to one scan.

    template       : template.npz arrays (vertices metres, faces, part, landmarks).
    scan           : (N, 3) metres; scan_normals (N, 3) unit, pointing out of the face.
    scan_landmarks : {ibug index: (3,) metres} on the scan, any subset (may be empty).
    neutral        : (n, 3) the neutral viseme's fitted vertices, or None for the neutral.
    Returns (skin vertices (k, 3) float64 in the scan's frame, report dict).
    """
    _check_points(scan, "clean_scan")
    if len(scan) < params.min_scan_points:
        raise InputError(
            f"clean_scan: {len(scan)} points, at least {params.min_scan_points} "
            f"needed for a fit; rescan or lower fit.min_scan_points"
        )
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
        s, rot, t, how = initial_alignment(
            tmpl,
            lm_skin,
            scan,
            scan_landmarks if lips_complete else {},
            scanner_m,
            regions.upper,
            params.icp_iterations,
        )
        stable = [i for i in STABLE_LANDMARKS if i in scan_landmarks and lm_skin[i] >= 0]
        if not lips_complete and len(stable) >= 4:
            given = np.array([scan_landmarks[i] for i in stable])
            apart = np.sqrt(
                np.mean(
                    np.sum(
                        (apply_similarity(s, rot, t, tmpl[lm_skin[stable]]) - given) ** 2, axis=1
                    )
                )
            )
            if apart > STABLE_APART_M:
                s, rot, t, how = initial_alignment(
                    tmpl,
                    lm_skin,
                    scan,
                    scan_landmarks,
                    scanner_m,
                    regions.upper,
                    params.icp_iterations,
                )
                how += f" (the scan's geometry put them {apart * 1e3:.0f} mm off)"
        start = apply_similarity(s, rot, t, tmpl)
    else:
        base = np.asarray(neutral, np.float64)[ids]
        stable = [i for i in STABLE_LANDMARKS if i in scan_landmarks and lm_skin[i] >= 0]
        s, rot, t = 1.0, np.eye(3), np.zeros(3)
        how = "from the neutral fit"
        if len(stable) >= 4:
            s, rot, t = umeyama(
                base[lm_skin[stable]], np.array([scan_landmarks[i] for i in stable]), False
            )
            how += f", landmarks ({len(stable)} stable)"
        s, rot, t = similarity_icp(
            base[regions.upper], scan, False, params.icp_iterations, s, rot, t
        )
        how += " + rigid ICP on the upper face"
        start = apply_similarity(s, rot, t, base)
    found_ids, found_pos, found = np.zeros(0, np.int64), np.zeros((0, 3)), {}
    # the head's axes from the upper face, which the jaw's turn below leaves where it is
    axes = upper_face_axes(tmpl, start, regions.upper)
    if params.profile_landmarks and not lips_complete:
        window = params.profile_window_mm * 1e-3
        lm0 = np.maximum(lm_skin, 0)
        feats = template_features(tmpl, faces, lm0, window)
        # (not on the neutral: the template's corners are not the person's, and the rest of
        # the visemes start from the neutral's)
        found_ids, found_pos, found = scan_lip_landmarks(
            scan,
            start,
            lm0,
            feats,
            *axes,
            window,
            stretch_columns=neutral is not None and params.corner_stretch,
        )
        # a lip landmark given wins over the profile's (a sparse set: corners and midpoints)
        given_lips = [i for i in LIP_LANDMARKS if i in scan_landmarks]
        keep = ~np.isin(found_ids, lm0[given_lips])
        found_ids, found_pos = found_ids[keep], found_pos[keep]
        found = {k: p for k, p in found.items() if k not in {f"ibug_{i}" for i in given_lips}}
        report["profile_landmarks"] = {k: [round(float(c), 6) for c in p] for k, p in found.items()}
    loop = skin_mouth_loop(template, ids)
    if (
        neutral is not None
        and params.jaw_start
        and loop is not None
        and (params.jaw_start_with_landmarks or not lips_complete)
    ):
        # Started closed, the lower lip's rows next to the opening can find the upper teeth
        # nearer than their own lip (the demo's E: 3.7 mm up on them, 0.5 with this turn).
        # The turn goes to the lower inner-lip midpoint the profile found (the opening's
        # bottom or the meeting line), else, and always when lip landmarks are given (they
        # pull the lips open themselves), to the chin's surface.
        target = None if 66 in scan_landmarks else found.get("ibug_66")
        start, report["jaw_start_deg"] = open_jaw(
            start, tmpl, faces, lm_skin, loop, regions, scan, scan_normals, target
        )
        how += (
            f", jaw turned {report['jaw_start_deg']:.1f} deg to the scan's "
            f"{'lower inner lip' if target is not None else 'chin'}"
        )
    if neutral is not None and params.corner_stretch and "ibug_48" in found and "ibug_54" in found:
        start, report["corner_stretch"] = stretch_to_corners(
            start, lm_skin, regions, found["ibug_48"], found["ibug_54"], axes
        )
        how += ", lips stretched sideways to the corners found"
    report["alignment"] = {
        "method": how,
        "scale": s,
        "rotation": rot.tolist(),
        "translation_m": t.tolist(),
    }
    t1 = time.perf_counter()
    known = sorted(i for i in scan_landmarks if 0 <= i < 68 and lm_skin[i] >= 0)
    lm_ids = np.r_[np.array([lm_skin[i] for i in known], np.int64), found_ids]
    lm_pos = np.r_[np.array([scan_landmarks[i] for i in known]).reshape(-1, 3), found_pos]
    lm_w = np.r_[np.ones(len(known)), np.full(len(found_ids), params.profile_weight)]
    jaw_rows = [r for r, i in enumerate(known) if i in JAW_LANDMARKS]
    if jaw_rows and params.jaw_patch_share > 0 and params.jaw_patch_sigma_mm > 0:
        lm_ids, lm_pos, lm_w = landmark_patches(
            tmpl,
            start,
            lm_ids,
            lm_pos,
            lm_w,
            jaw_rows,
            params.jaw_patch_share,
            params.jaw_patch_sigma_mm * 1e-3,
            boundary_vertices(faces, len(tmpl)),
        )
    border = scan_border(scan, params.border_neighbours, scan_normals)
    if all(i in known for i in LIP_LANDMARKS):
        rows = [known.index(i) for i in LIP_LANDMARKS]
        lateral = np.cross(axes[1], axes[0])
        prior = lip_landmark_prior(
            lm_pos[rows],
            start[lm_skin[list(LIP_LANDMARKS)]],
            lateral / np.linalg.norm(lateral),
            params,
        )
        report["lip_landmark_prior_mean_mm"] = round(
            float(np.linalg.norm(prior - lm_pos[rows], axis=1).mean() * 1e3), 3
        )
        lm_pos[rows] = prior

    def opening(i: int) -> float:
        """How far apart the given inner-lip landmark i and its partner across the mouth are
        (0 for a landmark with no partner given)."""
        pair = ACROSS_OPENING.get(i)
        return (
            float(np.linalg.norm(scan_landmarks[i] - scan_landmarks[pair]))
            if pair in scan_landmarks
            else 0.0
        )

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
            lm_pos[on_surface], scan, scan_normals, params.landmarks_onto_scan_mm * 1e-3
        )
    inner = (
        np.array([scan_landmarks[i] for i in INNER_LIP])
        if all(i in scan_landmarks for i in INNER_LIP)
        else None
    )
    fitted, steps = nonrigid_icp(
        start,
        faces,
        scan,
        scan_normals,
        border,
        lm_ids,
        lm_pos,
        lm_w,
        regions.lips,
        params,
        scale_m=0.1,
        mouth_loop=loop,
        head_axes=axes,
        inner_lip_m=inner,
        # the neutral's mouth is closed: nothing to see past there
        scanner_m=None if neutral is None else scanner_m,
        # which lip each rim vertex is on: the template's rest pose
        # has its lips apart (a fitted closed mouth may not)
        rim_side=None if loop is None else loop_sides(tmpl[loop], TEMPLATE_AXES),
    )
    t2 = time.perf_counter()
    report["steps"] = steps
    log.info("align %.2f s, non-rigid %.2f s", t1 - t0, t2 - t1)
    report["scan_border_points"] = int(border.sum())
    return fitted, report


def face_of(template: dict, scan: Points, scanner_m: np.ndarray, reach: float) -> FaceRegion | None:
    """The scan's face region: within `reach` times the template skin's own reach from its
    nose tip (iBUG 30) of the nose tip found on the scan. None where the template has no
    nose tip landmark (the whole scan is then the face)."""
    ids, _ = skin_submesh(template)
    landmarks = np.asarray(template["landmarks"])
    if len(landmarks) <= 30 or landmarks[30] < 0:
        return None
    vertices = np.asarray(template["vertices"], np.float64)
    own_reach = np.linalg.norm(vertices[ids] - vertices[landmarks[30]], axis=1).max()
    return find_face(scan, np.asarray(scanner_m, np.float64), reach * own_reach)


def fit_viseme(
    template: dict,
    scan: Points,
    scan_normals: np.ndarray,
    scan_landmarks: dict[int, np.ndarray],
    scanner_m: np.ndarray,
    neutral: Points | None,
    params: Params,
):
    """Fit one viseme: skin, then interior, on the scan's face region (`face_region`).
    Returns (vertices (n, 3) float64, report, per-vertex error mm (n,) for the error map,
    skin faces, skin vertices)."""
    from scipy.spatial import cKDTree

    _check_points(scan, "clean_scan")
    region = face_of(template, scan, scanner_m, params.face_reach)
    if region is not None:
        scan, scan_normals = scan[region.inside], scan_normals[region.inside]
    skin, report = fit_skin(
        template, scan, scan_normals, scan_landmarks, scanner_m, neutral, params
    )
    ids, faces = skin_submesh(template)
    start = (
        np.asarray(template["vertices"], np.float64)[ids]
        if neutral is None
        else np.asarray(neutral, np.float64)[ids]
    )
    full = np.asarray(template["vertices"], np.float64).copy()
    full[ids] = skin
    full, interior = place_interior(
        template,
        full,
        template.get("mouth_loop"),
        scan=scan,
        scanner_m=scanner_m,
        reference=neutral,
    )
    tmpl_skin = np.asarray(template["vertices"], np.float64)[ids]
    lm = np.asarray(template["landmarks"])
    remap = -np.ones(len(template["part"]), np.int64)
    remap[ids] = np.arange(len(ids))
    regions = template_regions(
        tmpl_skin, np.maximum(remap[np.maximum(lm, 0)], 0), params.lip_radius_mm * 1e-3
    )
    loop = skin_mouth_loop(template, ids)
    inside = None
    inner = None
    if loop is not None:
        upper_t = regions.upper
        inside = mouth_interior_points(scan, skin[loop], *upper_face_axes(tmpl_skin, skin, upper_t))
        part = np.asarray(template["part"])
        f_all = np.asarray(template["faces"])
        inner = (full, f_all[part[f_all].max(axis=1) > SKIN])
    errors, d = fit_errors(scan, skin, faces, regions.lip_eval, inside, inner)
    # where the scan held more than the face, judged on the face proper (the template's own
    # reach about the nose tip found), so that what the region holds beyond it (ears, the
    # neck) does not count against the fit
    cropped = region is not None and not region.inside.all()
    proper = region.within(scan, region.reach_m / params.face_reach) if cropped else slice(None)
    uncovered = float((d[proper] >= 0.010).mean())
    if errors["face"] is None or errors["face"]["mean_mm"] > 2.0 or uncovered > 0.6:
        extent = np.ptp(scan, axis=0).max()
        raise InputError(
            f"the fit diverged (mean scan distance "
            f"{errors['face']['mean_mm'] if errors['face'] else 'n/a'} mm over the face, "
            f"{uncovered:.0%} of the face farther than 10 mm from the fitted one); "
            f"the face region spans {extent:.3g} m: check [capture] units, that "
            f"scanner_position_m is where the scanner stood (the face toward it), and "
            f"that the scan shows a face"
        )
    collapsed = collapsed_fraction(start, skin, faces)
    on_skin = (d < 0.010) if inside is None else (d < 0.010) & ~inside
    _, vi = cKDTree(skin).query(scan[on_skin])
    verr = np.zeros(len(skin))
    np.maximum.at(verr, vi, d[on_skin] * 1e3)
    report.update(
        {
            "errors": errors,
            "collapsed_triangles": collapsed,
            "interior": interior,
            "landmarks_used": sorted(int(k) for k in scan_landmarks),
            "face_region": None if region is None else region.report(),
        }
    )
    return full, report, verr, faces, skin
