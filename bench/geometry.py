"""Geometry bench: cleanup + fit on ICT-FaceKit scans, figures vs issue 4's targets.

Run: .venv/bin/python bench/geometry.py [--no-landmarks] [--visemes sil,aa,...]
Prints per viseme: time, lip-region mean/p95 (noise-free scan points on the lips and skin within
25 mm of the mouth centre, to the fitted surface), fitted-skin-to-true-surface mean, lip
landmark error, mouth-opening error, collapsed triangles, and the ratios to the targets.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import geometry_data as gd  # noqa: E402
from stages.cleanup import Params as CleanParams, clean  # noqa: E402
from stages.fit import Params, closest_points_on_mesh, fit_viseme  # noqa: E402
from stages.generic_face import generic_face  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--no-landmarks", action="store_true")
    ap.add_argument("--visemes", default=",".join(gd.VISEME_SHAPES))
    args = ap.parse_args()
    if not gd.have_ict():
        print("ict-facekit data absent (../shared/data/ict-facekit)")
        return 1
    lm_given = not args.no_landmarks
    t_mean, t_p95, t_lm = (0.6, 2.0, 2.0) if lm_given else (1.0, 3.0, 3.0)
    tmpl = generic_face()
    lm = tmpl["landmarks"]
    neutral = None
    print(f"landmarks given: {lm_given}; targets lips mean <= {t_mean} mm, p95 <= {t_p95} mm, "
          f"lip landmarks and opening <= {t_lm} mm, whole mesh <= 1 mm, cleanup <= 1 s, fit <= 5 s")
    for vis in args.visemes.split(","):
        case = gd.ict_case(vis)
        sc = case["scan"]
        t0 = time.perf_counter()
        pts, nrm, crep = clean(sc["points"], np.zeros(3), CleanParams())
        t1 = time.perf_counter()
        lms = {i: case["landmarks"][i] for i in range(68)} if lm_given else {}
        full, rep, _, faces, skin = fit_viseme(tmpl, pts, nrm.astype(float), lms, np.zeros(3),
                                               neutral, Params(), f"fit[{vis}]")
        t2 = time.perf_counter()
        if neutral is None:
            neutral = full
        true = case["true_landmarks"]
        good = ~np.isnan(sc["clean"][:, 0])
        near = good & case["face_tri"][np.maximum(sc["tri"], 0)] & (
            np.linalg.norm(sc["clean"] - true[48:68].mean(0), axis=1) < 0.025)
        d, _ = closest_points_on_mesh(sc["clean"][near], skin, faces)
        dv, _ = closest_points_on_mesh(skin, case["vertices"], case["faces"][case["face_tri"]])
        lip_lm = np.linalg.norm(full[lm[48:68]] - true[48:68], axis=1).max() * 1e3
        gap = abs(np.linalg.norm(full[lm[62]] - full[lm[66]]) - np.linalg.norm(true[62] - true[66])) * 1e3
        mean, p95 = d.mean() * 1e3, np.percentile(d, 95) * 1e3
        print(f"{vis:4s} cleanup {t1 - t0:4.2f}s fit {t2 - t1:4.2f}s | lips mean {mean:.2f} "
              f"({mean / t_mean:.2f}x) p95 {p95:.2f} ({p95 / t_p95:.2f}x) | mesh->true "
              f"{dv.mean() * 1e3:.2f} | lip lm max {lip_lm:.2f} ({lip_lm / t_lm:.2f}x) | "
              f"opening err {gap:.2f} | collapsed {rep['collapsed_triangles']:.4f} | "
              f"poking {rep['interior']['poking_vertices']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
