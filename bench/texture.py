"""Texture benchmark: colour correction dE2000, bake PSNR against ground truth, bake time.

Run: .venv/bin/python bench/texture.py [--quick]

Run: .venv/bin/python bench/texture.py --workspace workspace --pipeline-only   (real outputs)

Targets (issue 5): mean dE2000 <= 1.5 after correction from >= 8 before on every demo photo
(after: over the patches the camera did not clip; over all 24 printed beside it);
PSNR >= 30 dB over covered texels against the ground-truth texture; bake <= 0.5 s at 512 and
<= 3 s at 2048 per viseme on 2 cores; the chart found and corrected on ../shared/data/colour.
Sections: a synthetic subject made here (a curved face-like surface with a bump in front, for
occlusion, and a photo with distortion); the studio's demo subject baked here on its own
ground-truth mesh; and, with --workspace, the pipeline's real baked textures from that
workspace's newest run record (runs/*.json): for every covered texel (coverage 255, seen in
the photo) its 3D point on that viseme's fitted mesh (the atlas triangle and barycentrics), the
studio's `albedo_at(point, viseme)` as truth, PSNR over covered texels per viseme (and split
into skin and mouth interior). That last figure measures the whole chain up to the texture
(scan, fit, atlas, colour, bake), including the fit's geometric error, not the bake alone.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import visemesh.texture.atlas  # noqa: E402
from stages.colour import Params as ColourParams  # noqa: E402
from visemesh.artefacts import read_coverage  # noqa: E402
from visemesh.texture.atlas import rasterise_atlas, texel_parts  # noqa: E402
from visemesh.texture.bake import SEEN, bake_texture, render_view  # noqa: E402
from visemesh.texture.camera import parse_camera  # noqa: E402
from visemesh.texture.chart import reference_rgb  # noqa: E402
from visemesh.texture.correction import correct_photo, find_chart  # noqa: E402
from visemesh.texture.photos import read_photo  # noqa: E402


def synthetic_scene(grid: int = 160, photo_px: int = 1536, tex_px: int = 512, seed: int = 0):
    """A textured surface in front of the scanner, its photo and its ground-truth texture.

    The surface is a height field z = -0.5 + 0.06 * bump over x, y in [-0.1, 0.1] m, with a
    nose-like bump that hides part of its own side from the camera (the camera is off-axis).
    Returns dict with vertices, faces, part, uv, faces_uv, camera, photo, truth (texture).
    """
    rng = np.random.default_rng(seed)
    s = np.linspace(-1, 1, grid)
    gx, gy = np.meshgrid(s, s[::-1])
    height = 0.04 * (1 - 0.5 * (gx**2 + gy**2)) + 0.03 * np.exp(
        -((gx / 0.15) ** 2 + (gy / 0.3) ** 2)
    )
    vertices = np.c_[0.1 * gx.ravel(), 0.12 * gy.ravel(), -0.5 + height.ravel()]
    idx = np.arange(grid * grid).reshape(grid, grid)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.r_[np.c_[a.ravel(), c.ravel(), b.ravel()], np.c_[b.ravel(), c.ravel(), d.ravel()]]
    uv = np.c_[(gx.ravel() + 1) / 2 * 0.96 + 0.02, (gy.ravel() + 1) / 2 * 0.96 + 0.02]
    # Ground truth: smooth colour waves plus fine detail, in linear light.
    t = (np.arange(tex_px) + 0.5) / tex_px
    u, v = np.meshgrid(t, t[::-1])
    phase = rng.uniform(0, 2 * np.pi, 3)
    truth = np.stack(
        [
            0.35
            + 0.25
            * np.sin(2 * np.pi * (3 * u + 2 * v) + phase[k])
            * np.cos(2 * np.pi * (1 + k) * v)
            for k in range(3)
        ],
        axis=-1,
    )
    truth = truth.astype(np.float32)
    angle = np.deg2rad(12)  # camera turned around y and moved sideways
    rot = np.diag([1.0, -1.0, -1.0]) @ np.array(
        [[np.cos(angle), 0, -np.sin(angle)], [0, 1, 0], [np.sin(angle), 0, np.cos(angle)]]
    )
    centre = np.array([0.5 * np.sin(angle) - 0.0, 0.0, -0.5 + 0.5 * np.cos(angle)])
    f = photo_px * 1.9
    cam = parse_camera(
        {
            "width": photo_px,
            "height": photo_px,
            "fx": f,
            "fy": f,
            "cx": photo_px / 2 - 0.5,
            "cy": photo_px / 2 - 0.5,
            "k1": -0.08,
            "k2": 0.02,
            "p1": 0.0005,
            "p2": -0.0003,
            "k3": 0.0,
            "rotation": rot.tolist(),
            "translation": (-rot @ centre).tolist(),
        }
    )
    photo = render_view(vertices, faces, uv, faces, truth, cam)
    return {
        "vertices": vertices,
        "faces": faces.astype(np.int32),
        "part": np.zeros(len(vertices), np.uint8),
        "uv": uv.astype(np.float32),
        "faces_uv": faces.astype(np.int32),
        "camera": cam,
        "photo": photo,
        "truth": truth,
    }


def psnr(a: np.ndarray, b: np.ndarray, peak: float = 1.0) -> float:
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(peak**2 / mse)


def bench_bake_time(repeats: int = 3) -> None:
    print(
        "== bake time per viseme (synthetic subject, 1536 px photo; target <= 0.5 s at 512, "
        "<= 3 s at 2048 on 2 cores)"
    )
    scene = synthetic_scene()
    for size, target in ((512, 0.5), (2048, 3.0)):
        visemesh.texture.atlas._RASTER_CACHE.clear()
        t0 = time.perf_counter()
        bake_texture(
            scene["photo"],
            scene["vertices"],
            scene["faces"],
            scene["uv"],
            scene["faces_uv"],
            scene["camera"],
            size,
        )
        first = time.perf_counter() - t0
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            bake_texture(
                scene["photo"],
                scene["vertices"],
                scene["faces"],
                scene["uv"],
                scene["faces_uv"],
                scene["camera"],
                size,
            )
            times.append(time.perf_counter() - t0)
        best = min(times)
        print(
            f"  {size:4d} px: first viseme {first:.2f} s (with the atlas raster), next "
            f"visemes {best:.2f} s; target {target} s -> ratio {best / target:.2f} "
            f"(first {first / target:.2f})"
        )


def bench_synthetic_psnr() -> None:
    print("== bake PSNR vs ground truth, synthetic subject (target >= 30 dB over covered texels)")
    for size in (512, 2048):
        scene = synthetic_scene(tex_px=size)
        tex, cov = bake_texture(
            scene["photo"],
            scene["vertices"],
            scene["faces"],
            scene["uv"],
            scene["faces_uv"],
            scene["camera"],
            size,
        )
        seen = cov == SEEN
        print(
            f"  {size:4d} px: seen {seen.mean():.1%} of texels, PSNR "
            f"{psnr(tex[seen], scene['truth'][seen]):.1f} dB"
        )


def bench_studio(visemes: tuple[str, ...], size: int) -> None:
    try:
        from studio import albedo, subject
        from studio import camera as studio_camera
    except ImportError as exc:
        print(f"== studio demo: not available ({exc}); skipped")
        return
    import tempfile

    print(
        f"== studio demo photos ({', '.join(visemes)}): colour dE2000 (target <= 1.5 after, "
        f">= 8 before) and bake PSNR at {size} px vs studio.albedo.texture (target >= 30 dB)"
    )
    cal = studio_camera.calibration()
    cam = parse_camera(studio_camera.calibration().to_json())
    params = ColourParams()
    neutral = None
    with tempfile.TemporaryDirectory() as tmp:
        for viseme in visemes:
            path = Path(tmp) / f"{viseme}.tif"
            studio_camera.write_photo(path, studio_camera.photo(viseme, cal))
            lin = read_photo(path, "srgb_display", path.name)
            t0 = time.perf_counter()
            corrected, rep = correct_photo(
                lin,
                studio_camera.CHART_NAME,
                params.method,
                params.degree,
                None,
                path.name,
                params.linearise,
            )
            t_colour = time.perf_counter() - t0
            g = subject.mesh(viseme)
            t0 = time.perf_counter()
            # with the parts, as the pipeline bakes (a texel is seen only where its own part
            # is nearest in its pixel: FF's lip tucked 1-2 mm behind the teeth is not)
            tex, cov = bake_texture(
                corrected, g.vertices, g.faces, g.uv, g.faces, cam, size, neutral, part=g.part
            )
            t_bake = time.perf_counter() - t0
            if neutral is None:
                neutral = tex
            truth = albedo.texture(viseme, size)
            seen = cov == SEEN
            skin = seen.copy()
            skin[int(size * (1 - subject.SKIN_V0)) :] = False
            print(
                f"  {viseme:4s} dE2000 mean {rep['de2000_before']['mean']:5.2f} -> "
                f"{rep['de2000_after']['mean']:4.2f} (max {rep['de2000_after']['max']:.2f}; "
                f"clipped patches {rep['clipped_patches']}, all 24: "
                f"{rep['de2000_after_all']['mean']:.2f}; chart by {rep['chart_found_by']}); "
                f"seen {seen.mean():.1%}; PSNR "
                f"{psnr(tex[seen], truth[seen]):.1f} dB (skin {psnr(tex[skin], truth[skin]):.1f})"
                f"; colour {t_colour:.2f} s, bake {t_bake:.2f} s"
            )


def newest_outputs(workspace: Path, *stages: str) -> dict[str, dict[str, str]]:
    """{node label: {output: path}} from the newest run record (runs/*.json) that holds a
    node of each of `stages` (a stage's name matches its items too: "bake" finds "bake[aa]")."""
    import json

    runs = sorted(
        (workspace / "runs").glob("*.json"), key=lambda p: p.stat().st_mtime, reverse=True
    )
    for path in runs:
        nodes = json.loads(path.read_text()).get("nodes") or []
        found = {
            n["label"]: {k: o["path"] for k, o in (n.get("outputs") or {}).items()}
            for n in nodes
            if isinstance(n, dict) and "label" in n
        }
        if all(any(k.split("[")[0] == stage for k in found) for stage in stages):
            return found
    raise SystemExit(
        f"{workspace}/runs: no run record with {', '.join(stages)} outputs; run `visemesh demo`"
    )


def pipeline_texture_psnr(workspace: Path) -> dict[str, dict[str, float]]:
    """PSNR (dB) of each baked texture's covered texels vs studio.albedo.albedo_at.

    Returns {viseme: {"all", "skin", "interior": dB, "covered": fraction of atlas texels}}.
    """
    from studio import albedo
    from visemesh.texture.images import read_exr

    outputs = newest_outputs(workspace, "bake", "uv_atlas")
    atlas = np.load(outputs["uv_atlas"]["atlas"])
    visemes = sorted(
        k[5:-1] for k in outputs if k.startswith("bake[") and f"fit[{k[5:-1]}]" in outputs
    )
    result = {}
    for v in visemes:
        tex = read_exr(Path(outputs[f"bake[{v}]"]["texture"]))
        size = tex.shape[0]
        coverage = read_coverage(Path(outputs[f"bake[{v}]"]["coverage"]), size).reshape(-1)
        fitted = np.load(outputs[f"fit[{v}]"]["fitted"])
        raster = rasterise_atlas(atlas["uv"], atlas["faces_uv"], size)
        seen = coverage[raster.texel] == SEEN
        tri, bary = raster.tri[seen], raster.bary[seen].astype(np.float64)
        corners = np.asarray(fitted["vertices"], np.float64)[np.asarray(fitted["faces"])[tri]]
        points = np.einsum("pk,pkd->pd", bary, corners)
        truth = albedo.albedo_at(points, v)
        ours = tex.reshape(-1, 3)[raster.texel[seen]]
        parts = texel_parts(raster, fitted["faces"], fitted["part"])[seen]
        skin = parts == 0
        result[v] = {
            "all": psnr(ours, truth),
            "skin": psnr(ours[skin], truth[skin]),
            "interior": psnr(ours[~skin], truth[~skin]) if (~skin).any() else float("nan"),
            "covered": float(seen.mean()),
        }
    return result


def bench_pipeline(workspace: Path) -> None:
    try:
        import studio.subject  # noqa: F401
    except ImportError as exc:
        print(f"== pipeline textures: studio.subject not importable ({exc}); skipped")
        return
    print(
        f"== pipeline's baked textures in {workspace} (newest run) vs studio albedo_at on the "
        f"fitted mesh, covered texels (target >= 30 dB)"
    )
    rows = pipeline_texture_psnr(workspace)
    for v, r in rows.items():
        print(
            f"  {v:4s} PSNR {r['all']:5.1f} dB (ratio {r['all'] / 30:4.2f}; skin "
            f"{r['skin']:5.1f}, interior {r['interior']:5.1f}) over {r['covered']:.1%} of texels"
        )
    worst = min(r["all"] for r in rows.values()) if rows else float("nan")
    print(f"  worst {worst:.1f} dB: {'meets' if worst >= 30 else 'misses'} the 30 dB target")


def bench_real_charts() -> None:
    data = ROOT.parent / "shared" / "data" / "colour"
    if not data.is_dir():
        print(f"== real charts: {data} absent; skipped")
        return
    print("== real ColorChecker photos (../shared/data/colour): found and corrected")
    ref = reference_rgb("ColorChecker24 - After November 2014")
    for stem in ("classic", "source1_img"):
        img = read_photo(data / f"{stem}.png", "srgb_display")
        corners = find_chart(img, ref, stem)
        for method, degree in (("Cheung 2004", 1), ("Finlayson 2015", 3), ("Vandermonde", 2)):
            for linearise in (False, True):
                _, rep = correct_photo(
                    img,
                    "ColorChecker24 - After November 2014",
                    method,
                    degree,
                    corners,
                    stem,
                    linearise,
                )
                print(
                    f"  {stem:12s} {method:15s} deg {degree} ramp {int(linearise)}: dE2000 "
                    f"mean {rep['de2000_before']['mean']:5.2f} -> "
                    f"{rep['de2000_after']['mean']:5.2f} (max {rep['de2000_after']['max']:.2f}; "
                    f"clipped {rep['clipped_patches']}, all 24: "
                    f"{rep['de2000_after_all']['mean']:.2f})"
                )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer visemes and repeats")
    parser.add_argument(
        "--workspace",
        type=Path,
        default=None,
        help="also measure the pipeline's real textures from this workspace",
    )
    parser.add_argument(
        "--pipeline-only", action="store_true", help="only the --workspace measurement"
    )
    args = parser.parse_args()
    if args.workspace is not None:
        bench_pipeline(args.workspace)
        if args.pipeline_only:
            return
    bench_bake_time(1 if args.quick else 3)
    bench_synthetic_psnr()
    bench_studio(("sil", "aa") if args.quick else ("sil", "aa", "ou", "FF", "PP"), 512)
    bench_real_charts()


if __name__ == "__main__":
    main()
