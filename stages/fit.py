"""Fit: the generic template deformed onto one viseme's scan (the paper's personal wireframe).

Inputs:  clean_scan  PLY point cloud with outward normals, metres, scanner frame (cleanup[v])
         template    template.npz (template)
         landmarks   landmarks.json, iBUG-68 points on the scan, possibly empty (capture[v])
         scanner     scanner.json, where the clean scan is seen from (cleanup[v])
         neutral     fitted.npz of the neutral viseme (fit[neutral]); None on the neutral itself
         photo       session [camera] photos: the viseme's photo, optional (a session of
                     scans alone fits them from their geometry)
         calibration session [camera] calibration: camera.json, where it was taken from; optional
Settings: camera.encoding (how the photo is encoded)
Outputs: fitted      fitted.npz: vertices (n, 3) float32 metres, faces, part, landmarks as the
                     template; the mouth interior placed for this viseme
                     (visemesh/registration/interior.py)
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
   pulled alone drew a spike). With no lip landmarks given, landmarks come from the scan's
   geometry (visemesh/registration/lip_features.py: the lips' profiles, the meeting line or
   opening, the mouth's corners), and a viseme's start has its jaw turned to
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
3. The mouth interior is placed from the fitted skin (visemesh/registration/interior.py).
4. Where lip landmarks are not given, the viseme's photo shows where the lips' red ends and
   where they meet (visemesh/registration/photo_lips.py): from the fit's lip landmarks, the
   photo's lip contours are found (by chromaticity, which needs no colour correction), put onto
   the scan through camera.json, and the viseme is fitted again with them as landmarks
   (`photo_landmarks`; fit.json's `photo_lips` and each landmark's source and edge contrast say
   what was taken).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline import InputError, Stage, StageContext
from visemesh.artefacts import FittedMesh, read_camera, read_fitted, read_template, write_fitted
from visemesh.formats import read_ply, write_json
from visemesh.geometry.scans import read_scanner
from visemesh.registration.fit import fit_viseme
from visemesh.registration.params import Params
from visemesh.registration.photo_lips import photo_landmarks
from visemesh.registration.report import error_png, landmark_sources
from visemesh.texture.photos import read_photo

VERSION = 98  # bump when the same inputs and params would give other bytes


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
        raise InputError(
            f"{path}: cannot read landmarks ({exc}); expected "
            f'{{"scheme": "ibug68", "points": {{"48": [x, y, z], ...}}}}'
        ) from None
    return {k: v for k, v in out.items() if 0 <= k < 68 and np.all(np.isfinite(v))}


def run(ctx: StageContext, params: Params) -> None:
    scan = read_ply(ctx.input("clean_scan"))
    if scan.normals is None:
        raise InputError(f"{ctx.input('clean_scan')}: no normals; run cleanup first")
    template = read_template(ctx.input("template")).arrays()
    lms = read_landmarks(ctx.input("landmarks"))
    scanner_m, seen_from = read_scanner(ctx.input("scanner"))
    neutral_path = ctx.input("neutral")
    neutral = None
    if neutral_path is not None:
        neutral = read_fitted(neutral_path).vertices.astype(np.float64)
    full, report, verr, faces, skin = fit_viseme(
        template, scan.points, scan.normals.astype(float), lms, scanner_m, neutral, params
    )
    lm = np.asarray(template["landmarks"])
    photo, lips = {}, None
    photo_path, calibration = ctx.input("photo"), ctx.input("calibration")
    lips_missing = any(i not in lms for i in range(48, 68))
    if params.photo_landmarks and lips_missing and photo_path and calibration:
        photo, lips = photo_landmarks(
            read_photo(photo_path, ctx.setting("camera.encoding")),
            read_camera(calibration),
            full[lm[48:68]],
            scan.points,
            lms,
            params.photo_max_move_mm,
        )
    if photo:
        full, report, verr, faces, skin = fit_viseme(
            template,
            scan.points,
            scan.normals.astype(float),
            {**photo, **lms},
            scanner_m,
            neutral,
            params,
        )
    if lips is not None:
        report["photo_lips"] = {
            "taken": len(photo),
            "found": len(lips.points),
            "shut": list(lips.shut),
            "why_none": lips.why or None,
            "pixels": {str(i): [round(float(c), 2) for c in q] for i, q in lips.pixels.items()},
        }
    report["landmark_source"] = (
        "capture landmarks.json (session, scanner or photos)"
        if lms
        else f"the viseme's photo (photo_lips): {len(photo)} lip landmarks"
        if photo
        else "the scan's profile (lip_features): " + ", ".join(sorted(report["profile_landmarks"]))
        if report.get("profile_landmarks")
        else "none: geometry only"
    )
    fitted_lm = np.where((lm >= 0)[:, None], full[np.maximum(lm, 0)], np.nan)
    report["landmarks"], counts = landmark_sources(
        fitted_lm,
        lms,
        report.get("profile_landmarks", {}),
        photo,
        lips.contrast if lips is not None else None,
    )
    line = (
        f"fit[{ctx.item}]: landmarks {counts['given']} given, {counts['photo']} from the photo, "
        f"{counts['scan profile']} from the scan's profiles, {counts['template']} where the "
        f"template's proportions put them"
    )
    if lips is not None and lips.why:
        line += f" (the photo gave none: {lips.why})"
    if neutral is None and not lms:
        # the neutral's proportions are every viseme's: say so once, where a user sees it
        ctx.log.warning("%s (not measured: give [capture] landmarks for the person's own)", line)
    else:
        ctx.log.info("%s", line)
    report["viseme"] = ctx.item
    report["reference"] = "template" if neutral is None else "fit[neutral]"
    if "view" in seen_from:  # a scan from every side: where cleanup found the face from
        report["view"] = seen_from["view"]
    write_fitted(
        ctx.output("fitted"),
        FittedMesh(
            full.astype(np.float32), template["faces"], template["part"], template["landmarks"]
        ),
    )
    write_json(
        ctx.output("landmarks_out"),
        {
            "scheme": "ibug68",
            "points": {
                str(i): [round(float(c), 7) for c in full[lm[i]]] for i in range(68) if lm[i] >= 0
            },
        },
    )
    write_json(ctx.output("report"), report)
    label = f"fit[{ctx.item}]" if ctx.item else "fit"
    error_png(
        ctx.output("error_map"),
        skin,
        faces,
        verr,
        f"{label}: mean {report['errors']['face']['mean_mm']:.2f} mm, lips p95 "
        f"{(report['errors']['lips'] or {}).get('p95_mm', float('nan')):.2f} mm",
    )
    ctx.log.info("mean %.3f mm over the face", report["errors"]["face"]["mean_mm"])


STAGE = Stage(
    name="fit",
    version=VERSION,
    params=Params,
    over="visemes",
    run=run,
    inputs={
        "clean_scan": "cleanup.clean_scan",
        "template": "template.template",
        "landmarks": "capture.landmarks",
        "scanner": "cleanup.scanner",
        "neutral": "fit[neutral].fitted",
        "photo": "session:camera.photos?",
        "calibration": "session:camera.calibration?",
    },
    outputs={
        "fitted": "fitted.npz",
        "report": "fit.json",
        "error_map": "fit_error.png",
        "landmarks_out": "landmarks.json",
    },
    publish={
        "landmarks_out": "meshes/{viseme}.landmarks.json",
        "error_map": "reports/fit_error_{viseme}.png",
        "report": "reports/fit_{viseme}.json",
    },
    settings=("camera.encoding",),
    tools=("scipy",),
)
