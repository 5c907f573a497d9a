"""Fidelity of the whole chain: each viseme rendered at weight 1 vs the studio's ground truth.

Target (issue 7): for every demo viseme, PSNR >= 30 dB and SSIM >= 0.95 over the face, the
frame rendered from the pipeline's fitted mesh + baked texture (render's blend with that
viseme's weight at 1) against the ground-truth subject (studio.subject: `mesh(viseme)` with
vertices/faces/uv/part and `texture(viseme, px)`, linear, row 0 = top) rendered by the same
rasteriser from the same camera. Both go through render's pure functions, so the comparison
measures scan -> fit -> colour -> bake -> blend, not two different renderers.

Inputs come from the newest run record of a workspace (workspace/runs/*.json: per node the
paths of fit[v].fitted, uv_atlas.atlas and texture[v].texture, the textures render uses), after
e.g. `visemesh demo`.
"Over the face" = pixels where both the ground-truth surface and the fitted face are seen
(lips, teeth and tongue included), eroded by 2 px so that a silhouette a pixel off does not
dominate: the template models the face, not the scalp and ears of the studio's head, so the
comparison is over the face the pipeline reproduces; the share of the ground truth's pixels that
this covers is printed beside each figure so that a fit that shrank cannot hide. SSIM is Wang et al. 2004 (Gaussian window
sigma 1.5, K1 0.01, K2 0.03) on luma, averaged over the mask, with each window's
statistics taken over the mask's pixels only: with whole-image windows (sessions 7-9) a window
on the face's outline compared our background with the truth's scalp, and the outermost 8 px
of the face, at SSIM 0.70 there against 0.98 with windows in the mask, held 48 % of RR's and
ou's SSIM deficit. That figure is printed beside it ("whole-image windows").

    .venv/bin/python bench/fidelity.py [--workspace workspace] [--size 512] [--by-part]
                                       [--blends]

--by-part: where each viseme's error lies. Both meshes are rendered once more with a texture
holding each texel's part code (skin, upper teeth, lower teeth, tongue, cavity), and the
squared error over the face is split by (the truth's part, ours) at each pixel: "truth cavity,
ours skin" is our lip where the person's mouth is open, "truth upper teeth, ours cavity" teeth
that our interior does not show there.

--blends: the frames between keyframes, which weight 1 never shows. For every pair of visemes
that follow each other in the run's timeline, the frame half-way (weights 0.5, 0.5) against
the truth blended the same way (the studio subject's meshes share one topology and one UV
layout: its vertices and its linear textures averaged with the same weights). A viseme's
texture that took another part's colour where its own fit was off can look right at weight 1
and still show on the lips in every frame next to it; this is where that shows.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy import ndimage

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from texture import newest_outputs  # noqa: E402  (bench/texture.py, beside this file)

from stages import render  # noqa: E402
from visemesh.artefacts import read_texture  # noqa: E402
from visemesh.rendering.framing import framing_camera  # noqa: E402
from visemesh.rendering.scene import make_scene, prepare_textures, render_chunk  # noqa: E402
from visemesh.texture import atlas as bake  # noqa: E402

TARGET_PSNR_DB, TARGET_SSIM = 30.0, 0.95


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """PSNR in dB of two (h, w, 3) uint8 sRGB images over mask (h, w) bool."""
    err = (a.astype(np.float64) - b.astype(np.float64))[mask]
    mse = float(np.mean(err**2)) if err.size else 0.0
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray, windows_in_mask: bool = True) -> float:
    """Mean SSIM (Wang et al. 2004) of the luma of two (h, w, 3) uint8 images over mask.

    windows_in_mask: each pixel's local means, variances and covariance are taken over the
    mask's pixels of its Gaussian window only (normalised convolution), so that a window at
    the face's outline compares the two faces and not our background with the truth's scalp;
    False: whole-image windows (the figure sessions 7-9 reported)."""
    luma = np.array([0.2126, 0.7152, 0.0722])
    x, y = (im.astype(np.float64) @ luma for im in (a, b))
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    blur = lambda z: ndimage.gaussian_filter(z, 1.5, truncate=3.5)  # noqa: E731
    if windows_in_mask:
        m = mask.astype(np.float64)
        weight = np.maximum(blur(m), 1e-12)
        g = lambda z: blur(z * m) / weight  # noqa: E731
    else:
        g = blur
    mx, my = g(x), g(y)
    vx, vy, cxy = g(x * x) - mx**2, g(y * y) - my**2, g(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    return float(s[mask].mean())


def render_one(vertices, uv, faces_uv, vertex_of_uv, texture, camera, size, samples=4):
    """One frame of one mesh + linear texture through render's rasteriser: (h, w, 3) uint8."""
    p = render.Params(samples=samples, texture_format="float16")
    scene = make_scene(
        np.asarray(vertices, np.float32)[None],
        uv,
        faces_uv,
        vertex_of_uv,
        prepare_textures([texture], p.texture_format),
        camera,
        size,
        p,
    )
    return render_chunk({"scene": scene, "weights": np.ones((1, 1), np.float32)})[0]


PART_LABELS = ("skin", "upper teeth", "lower teeth", "tongue", "cavity")


def part_texture(
    uv: np.ndarray,
    faces_uv: np.ndarray,
    faces: np.ndarray,
    part: np.ndarray,
    size: int,
    part_uv: dict | None = None,
) -> np.ndarray:
    """(size, size, 3) float32 texture whose value encodes the part code of each texel's
    triangle ((code + 0.5) / 5 in every channel), texels outside every triangle taking the
    nearest one's. part_uv {code: (u, v)}: parts whose triangles all sit on one uv point (the
    studio subject's interior) painted as a square around it."""
    raster = bake.rasterise_atlas(uv, faces_uv, size)
    code = np.full(size * size, -1.0)
    code[raster.texel] = bake.texel_parts(raster, faces, part)
    code = code.reshape(size, size)
    _, (ri, ci) = ndimage.distance_transform_edt(code < 0, return_indices=True)
    code = code[ri, ci]
    half = size // 20
    for c, (u, v) in (part_uv or {}).items():
        r0, c0 = int((1 - v) * size), int(u * size)
        code[max(r0 - half, 0) : r0 + half, max(c0 - half, 0) : c0 + half] = c
    return np.repeat(((code + 0.5) / len(PART_LABELS))[..., None], 3, axis=2).astype(np.float32)


def decode_parts(image: np.ndarray) -> np.ndarray:
    """Part codes (h, w) from a frame rendered with `part_texture` (sRGB uint8, no MSAA)."""
    x = image[..., 0].astype(np.float64) / 255.0
    linear = np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
    return np.clip(np.floor(linear * len(PART_LABELS)), 0, len(PART_LABELS) - 1).astype(int)


def error_by_part(ours, truth, ours_parts, truth_parts, mask, top: int = 4) -> list[tuple]:
    """[(share of the squared error, truth's part, our part, pixels)] over mask, largest first."""
    se = ((ours.astype(np.float64) - truth.astype(np.float64)) ** 2).sum(axis=2)
    total = max(float(se[mask].sum()), 1e-12)
    rows = []
    for a in range(len(PART_LABELS)):
        for b in range(len(PART_LABELS)):
            m = mask & (truth_parts == a) & (ours_parts == b)
            if m.any():
                rows.append((float(se[m].sum()) / total, a, b, int(m.sum())))
    return sorted(rows, reverse=True)[:top]


def face_mask(truth_cover: np.ndarray, ours_cover: np.ndarray) -> tuple[np.ndarray, float]:
    """Pixels where both surfaces are seen, eroded by 2 px; and the share of the truth's."""
    truth_mask = truth_cover[..., 0] > 128
    mask = ndimage.binary_erosion(truth_mask & (ours_cover[..., 0] > 128), iterations=2)
    return mask, mask.sum() / max(truth_mask.sum(), 1)


def timeline_pairs(outputs: dict, visemes: list[str]) -> list[tuple[str, str]]:
    """The distinct pairs of visemes that follow each other in the run's timeline keyframes
    (each sorted, in order of first appearance)."""
    import json

    keyframes = json.loads(Path(outputs["timeline"]["timeline"]).read_text())["keyframes"]
    seq = [k["viseme"] for k in keyframes if k["viseme"] in visemes]
    pairs = []
    for a, b in zip(seq, seq[1:]):
        pair = tuple(sorted((a, b)))
        if a != b and pair not in pairs:
            pairs.append(pair)
    return pairs


def blends(outputs: dict, atlas, fitted: dict, camera, size) -> None:
    """--blends: each pair of neighbouring visemes at weights 0.5, 0.5 against the truth's."""
    from studio import albedo, subject

    pairs = timeline_pairs(outputs, sorted(fitted))
    used = sorted({v for pair in pairs for v in pair})
    tex = {v: read_texture(Path(outputs[f"texture[{v}]"]["texture"])) for v in used}
    px = next(iter(tex.values())).shape[0]
    truth_mesh = {v: subject.mesh(v) for v in used}
    truth_tex = {v: albedo.texture(v, px) for v in used}
    a_uv = (atlas["uv"], atlas["faces_uv"], atlas["vertex_of_uv"])
    rows = []
    for a, b in pairs:
        ours_v = 0.5 * (fitted[a]["vertices"].astype(np.float64) + fitted[b]["vertices"])
        ours_t = (0.5 * (tex[a].astype(np.float64) + tex[b])).astype(np.float32)
        ga, gb = truth_mesh[a], truth_mesh[b]
        gt_v = 0.5 * (ga.vertices + gb.vertices)
        gt_t = (0.5 * (truth_tex[a].astype(np.float64) + truth_tex[b])).astype(np.float32)
        idx = np.arange(len(gt_v))
        ours = render_one(ours_v, *a_uv, ours_t, camera, size)
        truth = render_one(gt_v, ga.uv, ga.faces, idx, gt_t, camera, size)
        mask, _ = face_mask(
            render_one(gt_v, ga.uv, ga.faces, idx, np.ones_like(gt_t), camera, size, 0),
            render_one(ours_v, *a_uv, np.ones_like(ours_t), camera, size, 0),
        )
        rows.append(
            (
                f"{a}+{b}",
                psnr(ours, truth, mask),
                ssim(ours, truth, mask),
                ssim(ours, truth, mask, windows_in_mask=False),
            )
        )
    rows.sort(key=lambda r: r[1])
    for name, p, s, _ in rows:
        print(f"{name:7s} PSNR {p:6.2f} dB  SSIM {s:.4f}")
    print(
        f"{len(rows)} neighbouring pairs at 0.5/0.5: PSNR mean "
        f"{np.mean([r[1] for r in rows]):.2f} dB (lowest {rows[0][1]:.2f}), SSIM mean "
        f"{np.mean([r[2] for r in rows]):.4f} (whole-image windows "
        f"{np.mean([r[3] for r in rows]):.4f})"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workspace", type=Path, default=ROOT / "workspace")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument(
        "--by-part",
        action="store_true",
        help="split each viseme's squared error by (true part, our part)",
    )
    ap.add_argument(
        "--blends",
        action="store_true",
        help="neighbouring visemes half-way, against the truth blended alike",
    )
    args = ap.parse_args(argv)
    try:
        from studio import albedo, subject
    except ImportError as exc:
        raise SystemExit(
            f"studio.subject is not importable ({exc}); this bench needs the "
            f"virtual studio's ground truth"
        ) from None
    outputs = newest_outputs(args.workspace, "fit", "texture")
    atlas = np.load(outputs["uv_atlas"]["atlas"])
    visemes = sorted(
        k[4:-1] for k in outputs if k.startswith("fit[") and f"texture[{k[4:-1]}]" in outputs
    )
    fitted = {v: np.load(outputs[f"fit[{v}]"]["fitted"]) for v in visemes}
    size = (args.size, args.size)
    allv = np.concatenate([fitted[v]["vertices"] for v in visemes]).astype(np.float64)
    part = np.concatenate([fitted[v]["part"] for v in visemes])
    camera = framing_camera(allv, part, size, render.Params().fov_y_deg, render.Params().margin)
    if args.blends:
        blends(
            newest_outputs(args.workspace, "fit", "texture", "timeline"),
            atlas,
            fitted,
            camera,
            size,
        )
        return 0
    rows, ok = [], True
    for v in visemes:
        tex = read_texture(Path(outputs[f"texture[{v}]"]["texture"]))
        ours = render_one(
            fitted[v]["vertices"],
            atlas["uv"],
            atlas["faces_uv"],
            atlas["vertex_of_uv"],
            tex,
            camera,
            size,
        )
        gt = subject.mesh(v)
        gt_tex = albedo.texture(v, tex.shape[0])
        idx = np.arange(len(gt.vertices))
        truth = render_one(gt.vertices, gt.uv, gt.faces, idx, gt_tex, camera, size)
        # Face mask: where the ground-truth surface is seen (a white texture, no multisampling).
        cover = render_one(gt.vertices, gt.uv, gt.faces, idx, np.ones_like(gt_tex), camera, size, 0)
        white = np.ones_like(tex)
        ours_cover = render_one(
            fitted[v]["vertices"],
            atlas["uv"],
            atlas["faces_uv"],
            atlas["vertex_of_uv"],
            white,
            camera,
            size,
            0,
        )
        mask, share = face_mask(cover, ours_cover)
        p, s = psnr(ours, truth, mask), ssim(ours, truth, mask)
        s_whole = ssim(ours, truth, mask, windows_in_mask=False)
        ok &= p >= TARGET_PSNR_DB and s >= TARGET_SSIM
        split = []
        if args.by_part:
            ours_parts = decode_parts(
                render_one(
                    fitted[v]["vertices"],
                    atlas["uv"],
                    atlas["faces_uv"],
                    atlas["vertex_of_uv"],
                    part_texture(
                        atlas["uv"],
                        atlas["faces_uv"],
                        fitted[v]["faces"],
                        fitted[v]["part"],
                        tex.shape[0],
                    ),
                    camera,
                    size,
                    0,
                )
            )
            truth_parts = decode_parts(
                render_one(
                    gt.vertices,
                    gt.uv,
                    gt.faces,
                    idx,
                    part_texture(gt.uv, gt.faces, gt.faces, gt.part, tex.shape[0], subject.PART_UV),
                    camera,
                    size,
                    0,
                )
            )
            split = error_by_part(ours, truth, ours_parts, truth_parts, mask)
        rows.append((v, p, s, s_whole, share, split))
    for v, p, s, s_whole, share, split in rows:
        print(
            f"{v:6s} PSNR {p:6.2f} dB (target {TARGET_PSNR_DB:.0f}, ratio {p / TARGET_PSNR_DB:4.2f})  "
            f"SSIM {s:.4f} (target {TARGET_SSIM}, ratio {s / TARGET_SSIM:4.2f}; whole-image "
            f"windows {s_whole:.4f})  over {share:5.1%} of the true head's pixels"
        )
        for frac, a, b, n in split:
            print(
                f"         {frac:6.1%} of the squared error: truth {PART_LABELS[a]}, ours "
                f"{PART_LABELS[b]} ({n} px)"
            )
    print("all visemes meet the targets" if ok else "some visemes miss the targets")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
