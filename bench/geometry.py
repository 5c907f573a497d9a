"""Geometry bench: cleanup + fit (+ uv_atlas) figures vs issue 4's targets.

Run: .venv/bin/python bench/geometry.py [--data demo|ict|real-head|conditioning|dense|all]
                                        [--no-landmarks] [--photos]
                                        [--visemes sil,aa,...] [--atlas]
                                        [--set fit.param=value ...]

demo (default): the studio's synthetic subject (studio/subject.py), scanned as the emulated
    range finder scans it (same grid, 0.2 mm noise, 1 % outliers, holes, seed 0) with the
    demo's landmarks (truth + 0.5 mm noise, studio/demo.py), measured against the studio's
    ground truth: scan-to-surface mean/p95/max over the face and the lips (as fit.json),
    fitted skin to the true surface, lip landmarks 48-67 against the true ones, mouth opening
    (62-66) against the true one, collapsed triangles, cleanup and fit time per viseme.
    With --photos, the lip landmarks not given are found in each viseme's photo (the studio's,
    uncorrected; `photo_lips`) from a first fit's and the viseme fitted again with them (target
    with --no-landmarks: every lip landmark and the opening within 2 mm).
ict: scans sampled from ICT-FaceKit shapes (../shared/data/ict-facekit), figures measured from
    the noise-free scan points on the lips and skin within 25 mm of the mouth centre.
real-head: the real bust of ../shared/data/real-head (head, ears, neck, shoulders; no
    landmarks, so geometry only) scanned as it comes, frontal, turned 20 degrees, tipped 15,
    +y down and without its shoulders, and scanned from every side as a turntable does (120k
    points, exported about its centre, turned 0, 60 and 170 degrees): whether it fits, the face region kept, the nose tip
    found against the bust's, the face's scan distance, fit time, and how far each pose's
    fitted landmarks lie from the frontal fit's once the pose is undone (target 1 mm).
conditioning: ICT's neutral and the frontal bust fitted as they come, shuffled, and with 1e-9 m
    of jitter: the largest vertex move (target 0.3 mm).
dense: a scan of --dense-points (2M) of the bust written as a binary PLY, then read, cleaned
    and fitted: seconds per step (target 30 s from file to mesh).
--atlas: also times uv_atlas on the neutral fit and prints its chart count.
--set: fit parameters as `visemesh --set` takes them (fit.rim_edge_weight=0), to measure a
    step's share without editing the code.
--noise-mm, --turn-deg (ict): robustness beyond the issue's scans: range noise, and the head
    turned by yaw,pitch[,roll] degrees before it is scanned.
--points (ict): scan points sampled (the issue's 60000); a denser scan is thinned to cleanup's
    point budget (80000), so its cleanup and fit cost about what a scan that size costs.
--seeds (ict): noise draws to fit (scan sampling, range and landmark noise; the issue's is 0),
    with a summary over them: the fit without landmarks changes with small changes to its
    neutral, and one draw's figures moved by millimetres where three draws' did not.
Ratios are figure / target (<= 1 meets the target).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline import InputError  # noqa: E402
from pipeline.params import make_params, parse_overrides  # noqa: E402
from stages.fit import Params  # noqa: E402
from visemesh.geometry.cloud import Params as CleanParams  # noqa: E402
from visemesh.geometry.cloud import clean  # noqa: E402
from visemesh.geometry.mesh import closest_points_on_mesh  # noqa: E402
from visemesh.registration.fit import fit_viseme  # noqa: E402
from visemesh.registration.generic_face import generic_face  # noqa: E402
from visemesh.speech.visemes import INVENTORIES  # noqa: E402


def demo_scan(viseme: str) -> np.ndarray:
    """The points the capture stage gets from the emulated range finder (default grid)."""
    from studio.scanner import scan_points

    return scan_points(viseme)


def bench_demo(
    visemes: list[str], lm_given: bool, atlas: bool, params: Params = Params(), photos: bool = False
) -> bool:
    from studio import camera, landmarks, subject
    from visemesh.registration.photo_lips import photo_landmarks
    from visemesh.texture.camera import parse_camera
    from visemesh.texture.images import srgb_decode

    cam = parse_camera(camera.calibration().to_json())

    t_mean, t_p95, t_lm = (0.4, 1.5, 2.0) if lm_given else (1.0, 3.0, 2.0 if photos else 3.0)
    print(
        f"demo (studio subject), landmarks given: {lm_given}, photos: {photos}; targets: face mean <= {t_mean} mm"
        f", lips p95 <= {t_p95} mm, lip landmarks and opening <= {t_lm} mm, collapsed < 1 %, "
        f"cleanup <= 1 s, fit <= 5 s"
    )
    tmpl = generic_face()
    lm = tmpl["landmarks"]
    neutral = None
    ok = True
    rng_seed = 0
    for vis in visemes:
        raw = demo_scan(vis)
        t0 = time.perf_counter()
        pts, nrm, _ = clean(raw, np.zeros(3), CleanParams())
        t1 = time.perf_counter()
        lms = {}
        if lm_given:
            js = landmarks.landmarks_json(vis, noise_m=0.0005, seed=rng_seed)
            lms = {int(k): np.asarray(p) for k, p in js["points"].items()}
        full, rep, _, faces, skin = fit_viseme(
            tmpl, pts, nrm.astype(float), lms, np.zeros(3), neutral, params
        )
        taken = {}
        if photos:
            image = srgb_decode(camera.photo(vis)).astype(np.float32)
            taken, _ = photo_landmarks(
                image, cam, full[lm[48:68]], pts, lms, params.photo_max_move_mm
            )
        if taken:
            full, rep, _, faces, skin = fit_viseme(
                tmpl, pts, nrm.astype(float), {**taken, **lms}, np.zeros(3), neutral, params
            )
        t2 = time.perf_counter()
        if neutral is None:
            neutral = full
        gt = subject.mesh(vis)
        true = landmarks.landmarks(vis)
        skin_faces = gt.faces[np.all(gt.part[gt.faces] == 0, axis=1)]
        dv, _ = closest_points_on_mesh(skin, gt.vertices, skin_faces)
        lip_lm = np.linalg.norm(full[lm[48:68]] - true[48:68], axis=1)
        gap = (
            abs(np.linalg.norm(full[lm[62]] - full[lm[66]]) - np.linalg.norm(true[62] - true[66]))
            * 1e3
        )
        e = rep["errors"]
        col = rep["collapsed_triangles"]
        good = (
            e["face"]["mean_mm"] <= t_mean
            and e["lips"]["p95_mm"] <= t_p95
            and lip_lm.max() * 1e3 <= t_lm
            and gap <= t_lm
            and col < 0.01
        )
        ok &= good
        print(
            f"{vis:4s} clean {t1 - t0:4.2f}s fit {t2 - t1:4.2f}s | face mean "
            f"{e['face']['mean_mm']:.2f} ({e['face']['mean_mm'] / t_mean:.2f}x) p95 "
            f"{e['face']['p95_mm']:.2f} max {e['face']['max_mm']:.1f} | lips mean "
            f"{e['lips']['mean_mm']:.2f} p95 {e['lips']['p95_mm']:.2f} "
            f"({e['lips']['p95_mm'] / t_p95:.2f}x) | mesh->true mean {dv.mean() * 1e3:.2f} "
            f"p95 {np.percentile(dv, 95) * 1e3:.2f} | lip lm mean {lip_lm.mean() * 1e3:.2f} "
            f"max {lip_lm.max() * 1e3:.2f} ({lip_lm.max() * 1e3 / t_lm:.2f}x) | opening "
            f"{gap:.2f} | collapsed {100 * col:.2f} % | poking "
            f"{rep['interior']['poking_vertices']}"
            + (f" | photo landmarks {len(taken)}" if photos else "")
            + f" {'ok' if good else 'MISS'}"
        )
    if atlas and neutral is not None:
        from visemesh.geometry.uv import Params as UVParams
        from visemesh.geometry.uv import build_atlas

        p = UVParams()
        t0 = time.perf_counter()
        _, _, _, info = build_atlas(neutral, tmpl["faces"], 512, 2, p)
        print(f"uv_atlas: {time.perf_counter() - t0:.2f} s, {info}")
    return ok


def bench_ict(
    visemes: list[str] | None,
    lm_given: bool,
    noise_m: float = 0.0002,
    turn_deg: tuple[float, ...] = (0.0, 0.0),
    params: Params = Params(),
    seeds: tuple[int, ...] = (0,),
    points: int = 60000,
) -> bool:
    from tests import geometry_data as gd

    if not gd.have_ict():
        print("ict-facekit data absent (../shared/data/ict-facekit)")
        return False
    t_mean, t_p95, t_lm = (0.6, 2.0, 2.0) if lm_given else (1.0, 3.0, 3.0)
    print(
        f"ICT-FaceKit, landmarks given: {lm_given}; targets lips mean <= {t_mean} mm, p95 <= "
        f"{t_p95} mm, lip landmarks and opening <= {t_lm} mm, whole mesh <= 1 mm, cleanup <= "
        f"1 s, fit <= 5 s; range noise {noise_m * 1e3:.2f} mm, head turned {turn_deg} deg "
        f"(yaw, pitch[, roll]), {points} scan points"
    )
    ok = True
    worst = []  # per seed and viseme: the lip landmarks' largest error (mm)
    tmpl = generic_face()
    for seed in seeds:
        if len(seeds) > 1:
            print(f"noise draw {seed}")
        met, maxima = _ict_draw(
            tmpl, visemes, lm_given, (t_mean, t_p95, t_lm), noise_m, turn_deg, params, seed, points
        )
        ok &= met
        worst += maxima
    if len(seeds) > 1:
        print(
            f"over {len(seeds)} draws: lip landmarks max, mean over fits {np.mean(worst):.2f} "
            f"mm, worst {np.max(worst):.2f} mm, {int(np.sum(np.array(worst) <= t_lm))} of "
            f"{len(worst)} fits within {t_lm} mm"
        )
    return ok


def _ict_draw(
    tmpl, visemes, lm_given, targets, noise_m, turn_deg, params, seed, points
) -> tuple[bool, list[float]]:
    """One noise draw of the ICT cases (scan sampling, range noise, landmark noise): each viseme
    fitted from the neutral's fit, a line of figures each against `targets` (lips mean, p95,
    lip landmarks; mm). Returns (every target met, the lip landmarks' largest error per
    viseme, mm)."""
    from tests import geometry_data as gd

    t_mean, t_p95, t_lm = targets
    lm = tmpl["landmarks"]
    neutral = None
    ok = True
    maxima = []
    for vis in visemes or list(gd.VISEME_SHAPES):
        case = gd.ict_case(vis, seed=seed, noise_m=noise_m, turn_deg=turn_deg, n_points=points)
        sc = case["scan"]
        t0 = time.perf_counter()
        pts, nrm, crep = clean(sc["points"], np.zeros(3), CleanParams())
        t1 = time.perf_counter()
        lms = {i: case["landmarks"][i] for i in range(68)} if lm_given else {}
        full, rep, _, faces, skin = fit_viseme(
            tmpl, pts, nrm.astype(float), lms, np.zeros(3), neutral, params
        )
        t2 = time.perf_counter()
        if neutral is None:
            neutral = full
        true = case["true_landmarks"]
        good = ~np.isnan(sc["clean"][:, 0])
        near = (
            good
            & case["face_tri"][np.maximum(sc["tri"], 0)]
            & (np.linalg.norm(sc["clean"] - true[48:68].mean(0), axis=1) < 0.025)
        )
        d, _ = closest_points_on_mesh(sc["clean"][near], skin, faces)
        dv, _ = closest_points_on_mesh(skin, case["vertices"], case["faces"][case["face_tri"]])
        lip_lm = np.linalg.norm(full[lm[48:68]] - true[48:68], axis=1).max() * 1e3
        gap = (
            abs(np.linalg.norm(full[lm[62]] - full[lm[66]]) - np.linalg.norm(true[62] - true[66]))
            * 1e3
        )
        mean, p95 = d.mean() * 1e3, np.percentile(d, 95) * 1e3
        # the person's proportions (issue 21: brows, eyes, nose 17-47 within 3 mm mean and 6 mm
        # max; the outer eye corners' distance within 2 mm)
        upper = np.linalg.norm(full[lm[17:48]] - true[17:48], axis=1) * 1e3
        eyes = abs(
            np.linalg.norm(full[lm[36]] - full[lm[45]]) - np.linalg.norm(true[36] - true[45])
        )
        met = (
            mean <= t_mean
            and p95 <= t_p95
            and lip_lm <= t_lm
            and gap <= t_lm
            and dv.mean() <= 0.001
            and rep["collapsed_triangles"] < 0.01
        )
        ok &= met
        maxima.append(lip_lm)
        print(
            f"{vis:4s} cleanup {t1 - t0:4.2f}s ({crep['kept']} kept) fit {t2 - t1:4.2f}s | "
            f"lips mean {mean:.2f} "
            f"({mean / t_mean:.2f}x) p95 {p95:.2f} ({p95 / t_p95:.2f}x) | mesh->true "
            f"{dv.mean() * 1e3:.2f} | lip lm max {lip_lm:.2f} ({lip_lm / t_lm:.2f}x) | "
            f"opening err {gap:.2f} | brows/eyes/nose {upper.mean():.2f}/{upper.max():.2f}, "
            f"eye corners apart {eyes * 1e3:.2f} | collapsed {rep['collapsed_triangles']:.4f} | "
            f"poking {rep['interior']['poking_vertices']} {'ok' if met else 'MISS'}"
        )
    return ok, maxima


REAL_HEAD_POSES = {
    "frontal": ((0.0, 0.0), True),
    "turned 20": ((20.0, 0.0), True),
    "tipped 15": ((0.0, 15.0), True),
    "+y down": ((0.0, 0.0, 180.0), True),
    "no shoulders": ((0.0, 0.0), False),
}


def bench_real_head(params: Params) -> bool:
    from tests import geometry_data as gd
    from tests import real_head

    if not real_head.BUST.is_file():
        print(f"real-head data absent ({real_head.BUST})")
        return False
    template = generic_face(1.25, 4.0)
    lm = template["landmarks"]
    tip = np.array([0.0, 0.0, -0.5])  # where bust_scan puts the bust's nose tip
    print(
        "real-head bust (geometry only): pose | face region | nose tip found | face mean/p95 "
        "| fit s | landmarks vs frontal after undoing the pose (mean / max, target 1 mm)"
    )
    frontal, ok = None, True
    for name, (turn, shoulders) in REAL_HEAD_POSES.items():
        scan = real_head.bust_scan(turn, shoulders=shoulders)
        pts, nrm, _ = clean(scan["points"], np.zeros(3), CleanParams())
        t0 = time.perf_counter()
        try:
            full, rep, *_ = fit_viseme(
                template, pts, nrm.astype(float), {}, np.zeros(3), None, params
            )
        except InputError as exc:
            print(f"  {name}: MISS {exc}")
            ok = False
            continue
        seconds = time.perf_counter() - t0
        undone = (full[lm] - tip) @ gd.head_turn(*turn) + tip
        frontal = undone if frontal is None else frontal
        d = np.linalg.norm(undone - frontal, axis=1) * 1e3
        region, face = rep["face_region"], rep["errors"]["face"]
        found = np.linalg.norm(np.array(region["nose_tip_m"]) - tip) * 1e3
        consistent = d.mean() <= 1.0
        ok &= consistent
        print(
            f"  {name}: {region['points']}/{region['of']} points | {found:.1f} mm | "
            f"{face['mean_mm']:.2f}/{face['p95_mm']:.2f} mm | {seconds:.1f} | "
            f"{d.mean():.2f} / {d.max():.2f} mm {'ok' if consistent else 'MISS'}"
        )
    for turn in ((0.0, 0.0), (60.0, 0.0), (170.0, 20.0)):
        name = f"turntable {turn}"
        sc = real_head.bust_all_round(turn, n_points=120000)
        t0 = time.perf_counter()
        try:
            pts, nrm, scanner = seen_from_the_face(sc["points"])
            full, rep, *_ = fit_viseme(template, pts, nrm.astype(float), {}, scanner, None, params)
        except InputError as exc:
            print(f"  {name}: MISS {exc}")
            ok = False
            continue
        seconds = time.perf_counter() - t0
        undone = (full[lm] - sc["nose_tip"]) @ gd.head_turn(*turn) + tip
        d = np.linalg.norm(undone - frontal, axis=1) * 1e3 if frontal is not None else np.nan
        face = rep["errors"]["face"]
        found = np.linalg.norm(np.array(rep["face_region"]["nose_tip_m"]) - sc["nose_tip"]) * 1e3
        consistent = bool(np.mean(d) <= 1.0)
        ok &= consistent
        print(
            f"  {name}: {len(pts)} of {len(sc['points'])} points seen from the face | "
            f"{found:.1f} mm | {face['mean_mm']:.2f}/{face['p95_mm']:.2f} mm | {seconds:.1f} "
            f"(cleanup included) | {np.mean(d):.2f} / {np.max(d):.2f} mm "
            f"{'ok' if consistent else 'MISS'}"
        )
    return ok


def seen_from_the_face(points: np.ndarray):
    """What the cleanup stage does with a scan from every side (stages/cleanup.py). Returns
    (points, normals, the position they are seen from)."""
    from visemesh.registration import face_region

    seen, view, _ = face_region.seen_from_the_face(points)
    kept, normals, _ = clean(points[seen], view, CleanParams())
    return kept, normals, view


def bench_conditioning(params: Params) -> bool:
    """The same scan fitted as it comes, with its points shuffled, and with 1e-9 m of jitter:
    how far any vertex moves (issue 21's target 0.3 mm), on ICT's neutral and the real bust."""
    from tests import geometry_data as gd
    from tests import real_head

    print("conditioning: largest vertex move, shuffled / jittered 1e-9 m (target 0.3 mm)")
    ok = True
    for name, template, scan in (
        ("ICT neutral", generic_face(), lambda: gd.ict_case("sil")["scan"]["points"]),
        ("real bust", generic_face(1.25, 4.0), lambda: real_head.bust_scan()["points"]),
    ):
        if not (gd.have_ict() if name.startswith("ICT") else real_head.BUST.is_file()):
            print(f"  {name}: data absent")
            ok = False
            continue
        raw = scan()
        rng = np.random.default_rng(7)

        def fitted(points):
            kept, normals, _ = clean(points, np.zeros(3), CleanParams())
            return fit_viseme(template, kept, normals.astype(float), {}, np.zeros(3), None, params)[
                0
            ]

        base = fitted(raw)
        moves = [
            np.linalg.norm(fitted(changed) - base, axis=1).max() * 1e3
            for changed in (
                raw[rng.permutation(len(raw))],
                raw + rng.normal(0.0, 1e-9, raw.shape),
            )
        ]
        met = max(moves) <= 0.3
        ok &= met
        print(
            f"  {name}: {moves[0]:.4f} / {moves[1]:.4f} mm "
            f"({max(moves) / 0.3:.2f}x) {'ok' if met else 'MISS'}"
        )
    return ok


def bench_dense_file(n_points: int, params: Params) -> bool:
    """A scan of `n_points` of the real bust written as a binary PLY, then read, cleaned and
    fitted as the pipeline does: seconds per step (issue 21's target: 2M points <= 30 s)."""
    import tempfile

    from tests import real_head
    from visemesh.formats import write_ply
    from visemesh.geometry.scans import read_scan

    if not real_head.BUST.is_file():
        print(f"real-head data absent ({real_head.BUST})")
        return False
    scan = real_head.bust_scan(n_points=n_points)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "dense.ply"
        write_ply(path, scan["points"].astype(np.float32))
        mb = path.stat().st_size / 1e6
        t0 = time.perf_counter()
        points = read_scan(path).points
        t1 = time.perf_counter()
    kept, normals, report = clean(points, np.zeros(3), CleanParams())
    t2 = time.perf_counter()
    fit_viseme(generic_face(1.25, 4.0), kept, normals.astype(float), {}, np.zeros(3), None, params)
    t3 = time.perf_counter()
    total = t3 - t0
    print(
        f"dense scan, {len(points)} points ({mb:.0f} MB binary PLY): read {t1 - t0:.1f} s, "
        f"cleanup {t2 - t1:.1f} s ({report['kept']} kept), fit {t3 - t2:.1f} s; file to fitted "
        f"mesh {total:.1f} s (target 30 s, {total / 30:.2f}x)"
    )
    return total <= 30


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--data",
        choices=("demo", "ict", "real-head", "conditioning", "dense", "all"),
        default="demo",
    )
    ap.add_argument(
        "--dense-points", type=int, default=2_000_000, help="dense: points in the scan file"
    )
    ap.add_argument("--no-landmarks", action="store_true")
    ap.add_argument("--photos", action="store_true", help="demo: lip landmarks from the photos")
    ap.add_argument("--visemes", default="")
    ap.add_argument("--atlas", action="store_true")
    ap.add_argument("--noise-mm", type=float, default=0.2, help="ict: range noise (issue: 0.2)")
    ap.add_argument(
        "--turn-deg", default="0,0", help="ict: head turned by yaw,pitch[,roll] degrees"
    )
    ap.add_argument(
        "--points",
        type=int,
        default=60000,
        help="ict: scan points sampled (issue: 60000; cleanup thins past 80000)",
    )
    ap.add_argument(
        "--seeds", default="0", help="ict: noise draws, e.g. 0,1,2 (a summary over them is printed)"
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        dest="overrides",
        help="fit.param=value, as visemesh --set",
    )
    args = ap.parse_args()
    overrides = parse_overrides(args.overrides)
    if set(overrides) - {"fit"}:
        raise SystemExit(f"--set: only fit parameters here, not {sorted(set(overrides) - {'fit'})}")
    params = make_params("fit", Params, overrides.get("fit", {}))
    chosen = [v for v in args.visemes.split(",") if v]
    lm_given = not args.no_landmarks
    met = []
    if args.data in ("demo", "all"):
        demo_visemes = chosen or list(INVENTORIES["mpeg4"])
        met.append(bench_demo(demo_visemes, lm_given, args.atlas, params, args.photos))
    if args.data in ("ict", "all"):
        turn = tuple(float(x) for x in args.turn_deg.split(","))
        seeds = tuple(int(x) for x in args.seeds.split(","))
        met.append(
            bench_ict(
                chosen or None, lm_given, args.noise_mm * 1e-3, turn, params, seeds, args.points
            )
        )
    if args.data in ("real-head", "all"):
        met.append(bench_real_head(params))
    if args.data in ("conditioning", "all"):
        met.append(bench_conditioning(params))
    if args.data in ("dense", "all"):
        met.append(bench_dense_file(args.dense_points, params))
    # Figures, not a gate: `make bench` runs every bench whatever it measures.
    print("every target met" if all(met) else "some targets missed (MISS above)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
