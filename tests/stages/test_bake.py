"""bake stage: projection, rasterisation, visibility, fill, errors, determinism."""
from __future__ import annotations

import importlib
import json

import numpy as np
import pytest

from pipeline import InputError, StageContext
from visemesh.texture import images

B = importlib.import_module("stages.bake")
C = importlib.import_module("stages.colour")


def look_camera(size=320, centre=(0.03, 0.0, 0.0), target=(0.0, 0.0, -0.5), f=None,
                k1=-0.08, k2=0.02, p1=0.0005, p2=-0.0003):
    """A camera at ``centre`` looking at ``target`` (scanner frame), OpenCV axes."""
    c, tgt = np.asarray(centre, float), np.asarray(target, float)
    z = (tgt - c) / np.linalg.norm(tgt - c)
    x = np.cross(z, [0.0, -1.0, 0.0])          # camera y is down, so world up is -y_cam
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.stack([x, y, z])
    f = f or size * 2.0
    return B.parse_camera({"width": size, "height": size, "fx": f, "fy": f,
                           "cx": size / 2 - 0.5, "cy": size / 2 - 0.5, "k1": k1, "k2": k2,
                           "p1": p1, "p2": p2, "k3": 0.0, "rotation": rot.tolist(),
                           "translation": (-rot @ c).tolist()})


def surface(grid=48, occluder=True):
    """A curved sheet at z ~ -0.5 (uv = its own parameters) and, optionally, a small plate in
    front of its left half that hides part of it from the camera (uv in a separate chart)."""
    s = np.linspace(-1, 1, grid)
    gx, gy = np.meshgrid(s, s[::-1])
    v = np.c_[0.08 * gx.ravel(), 0.08 * gy.ravel(), -0.5 + 0.02 * (1 - gx.ravel() ** 2)]
    uv = np.c_[(gx.ravel() + 1) / 2 * 0.6 + 0.02, (gy.ravel() + 1) / 2 * 0.96 + 0.02]
    idx = np.arange(grid * grid).reshape(grid, grid)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.r_[np.c_[a.ravel(), c.ravel(), b.ravel()], np.c_[b.ravel(), c.ravel(), d.ravel()]]
    part = np.zeros(len(v), np.uint8)
    if occluder:
        n = len(v)
        plate = np.array([[-0.07, -0.02, -0.44], [-0.03, -0.02, -0.44], [-0.07, 0.02, -0.44],
                          [-0.03, 0.02, -0.44]])
        v = np.r_[v, plate]
        uv = np.r_[uv, [[0.7, 0.3], [0.95, 0.3], [0.7, 0.55], [0.95, 0.55]]]
        faces = np.r_[faces, [[n, n + 2, n + 1], [n + 1, n + 2, n + 3]]]
        part = np.r_[part, np.full(4, 4, np.uint8)]
    return v, faces.astype(np.int32), uv.astype(np.float32), part


def pattern(size):
    t = (np.arange(size) + 0.5) / size
    u, v = np.meshgrid(t, t[::-1])
    return np.stack([0.4 + 0.3 * np.sin(2 * np.pi * (2 * u + v)),
                     0.4 + 0.3 * np.cos(2 * np.pi * 3 * v),
                     0.3 + 0.2 * np.sin(2 * np.pi * 4 * u)], axis=-1).astype(np.float32)


def psnr(a, b):
    return 10 * np.log10(1 / np.mean((np.asarray(a, float) - np.asarray(b, float)) ** 2))


def test_project_matches_opencv():
    cv2 = pytest.importorskip("cv2")
    cam = look_camera()
    pts = np.random.default_rng(0).uniform([-0.1, -0.1, -0.6], [0.1, 0.1, -0.4], (50, 3))
    ours, z = B.project(pts, cam)
    rvec, _ = cv2.Rodrigues(cam.R)
    dist = np.array([cam.k1, cam.k2, cam.p1, cam.p2, cam.k3])
    k = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]])
    theirs, _ = cv2.projectPoints(pts, rvec, cam.t, k, dist)
    assert np.allclose(ours, theirs.reshape(-1, 2), atol=1e-6)
    assert (z > 0).all()
    ours32, _ = B.project(pts, cam, np.float32)
    assert ours32.dtype == np.float32 and np.allclose(ours32, ours, atol=2e-3)


def test_rasterise_covers_the_triangle_area_with_exact_barycentrics():
    tri = np.array([[[2.3, 1.7], [40.2, 5.1], [10.4, 30.9]]])
    pix, t, bary, _ = B.rasterise(tri, 50, 40)
    (ax, ay), (bx, by), (cx, cy) = tri[0] - tri[0, 0]
    area = 0.5 * abs(bx * cy - cx * by)
    assert abs(len(pix) - area) < 0.05 * area
    assert (t == 0).all() and bary.dtype == np.float32
    xy = np.c_[pix % 50, pix // 50]
    assert np.allclose(bary @ tri[0], xy, atol=1e-3)
    assert np.allclose(bary.sum(axis=1), 1, atol=1e-5)


def test_rasterise_interpolates_depth_and_clips_to_the_image():
    tri = np.array([[[-10.0, -10.0], [30.0, -10.0], [-10.0, 30.0]]])
    pix, _, _, z = B.rasterise(tri, 16, 16, depth=np.array([[1.0, 1.0, 1.0]]))
    assert pix.min() >= 0 and pix.max() < 256 and np.allclose(z, 1.0)


def test_pull_push_keeps_known_and_fills_smoothly():
    rng = np.random.default_rng(0)
    img = rng.random((40, 56, 3)).astype(np.float32)
    known = rng.random((40, 56)) < 0.2
    out = B.pull_push(img, known)
    assert np.array_equal(out[known], img[known])
    assert np.isfinite(out).all() and out.min() >= 0 and out.max() <= 1
    flat = np.full((40, 56, 3), 0.3, np.float32)
    assert np.allclose(B.pull_push(flat, known), 0.3)


def bake_scene(size=128, occluder=True, neutral=None, cam=None):
    v, f, uv, part = surface(occluder=occluder)
    cam = cam or look_camera()
    truth = pattern(size)
    photo = B.render_view(v, f, uv, f, truth, cam)
    tex, cov = B.bake_texture(photo, v, f, uv, f, cam, size, neutral)
    return tex, cov, truth, (v, f, uv, part, cam)


def test_bake_recovers_the_ground_truth_texture():
    tex, cov, truth, _ = bake_scene(occluder=False)
    seen = cov == B.SEEN
    assert tex.shape == (128, 128, 3) and tex.dtype == np.float32 and cov.dtype == np.uint8
    assert seen.mean() > 0.5
    assert psnr(tex[seen], truth[seen]) > 30
    # Outside the charts everything is padded (no black that would bleed into mipmaps).
    assert (cov == B.OUTSIDE).any() and tex[cov == B.OUTSIDE].min() > 0.01


def test_occluded_texels_are_not_seen_and_come_from_neutral():
    _, cov_free, _, _ = bake_scene(occluder=False)
    neutral = np.full((128, 128, 3), 0.5, np.float32)
    tex, cov, truth, _ = bake_scene(neutral=neutral)
    # The plate hides part of the sheet: those texels are filled from the neutral texture.
    sheet = np.zeros((128, 128), bool)
    sheet[:, : int(0.62 * 128)] = True
    hidden = sheet & (cov_free == B.SEEN) & (cov == B.FROM_NEUTRAL)
    assert hidden.sum() > 100
    # the neutral's grey, shifted toward this photo's light by at most NEUTRAL_OFFSET_MAX
    assert np.abs(tex[cov == B.FROM_NEUTRAL] - 0.5).max() <= B.NEUTRAL_OFFSET_MAX + 1e-6
    seen = cov == B.SEEN
    assert psnr(tex[seen], truth[seen]) > 30         # no plate colour leaked onto the sheet


def test_texture_is_normalised_per_triangle_across_shapes():
    """A deformed viseme bakes into the same layout: a texel keeps its (s, t)."""
    v, f, uv, part = surface(occluder=False)
    cam = look_camera()
    truth = pattern(128)
    moved = v.copy()
    moved[:, 1] *= 1 + 0.5 * np.exp(-(v[:, 0] / 0.03) ** 2)     # stretch the middle vertically
    photo = B.render_view(moved, f, uv, f, truth, cam)
    tex, cov = B.bake_texture(photo, moved, f, uv, f, cam, 128)
    seen = cov == B.SEEN
    assert psnr(tex[seen], truth[seen]) > 30


def test_oblique_triangles_are_not_used():
    v, f, uv, _ = surface(occluder=False)
    cam = look_camera()
    photo = np.ones((cam.height, cam.width, 3), np.float32)
    _, cov = B.bake_texture(photo, v, f, uv, f, cam, 64)
    _, strict = B.bake_texture(photo, v, f, uv, f, cam, 64, params=B.Params(min_cos=0.995))
    # The sheet curves away at its sides: only the part facing the camera survives.
    assert 0 < (strict == B.SEEN).sum() < 0.8 * (cov == B.SEEN).sum()


def test_mismatched_atlas_is_an_input_error():
    v, f, uv, _ = surface(occluder=False)
    with pytest.raises(InputError, match="re-run uv_atlas"):
        B.bake_texture(np.zeros((320, 320, 3), np.float32), v, f, uv, f[:-1], look_camera(), 64)


def good_calibration():
    cam = look_camera()
    return {"width": cam.width, "height": cam.height, "fx": cam.fx, "fy": cam.fy, "cx": cam.cx,
            "cy": cam.cy, "k1": cam.k1, "k2": cam.k2, "p1": cam.p1, "p2": cam.p2, "k3": cam.k3,
            "rotation": [list(r) for r in cam.rotation], "translation": list(cam.translation)}


def test_missing_calibration_fields_are_named():
    data = good_calibration()
    del data["k1"], data["translation"]
    with pytest.raises(InputError, match=r"camera.json: missing calibration fields \['k1', "
                                         r"'translation'\]"):
        B.parse_camera(data)


def test_bad_rotation_is_rejected():
    data = good_calibration()
    data["rotation"] = [[2, 0, 0], [0, 1, 0], [0, 0, 1]]
    with pytest.raises(InputError, match="not a rotation matrix"):
        B.parse_camera(data)


def stage_inputs(tmp_path, photo_size=320):
    v, f, uv, part = surface()
    cam = look_camera()
    photo = B.render_view(v, f, uv, f, pattern(128), cam)
    if photo_size != 320:
        photo = np.zeros((photo_size, photo_size, 3), np.float32)
    images.write_exr(tmp_path / "photo_linear.exr", photo)
    np.savez(tmp_path / "fitted.npz", vertices=v.astype(np.float32), faces=f, part=part,
             landmarks=np.full(68, -1, np.int32))
    np.savez(tmp_path / "atlas.npz", uv=uv, faces_uv=f, vertex_of_uv=np.arange(len(uv),
                                                                               dtype=np.int32))
    (tmp_path / "camera.json").write_text(json.dumps(good_calibration()))
    return {"photo": tmp_path / "photo_linear.exr", "fitted": tmp_path / "fitted.npz",
            "atlas": tmp_path / "atlas.npz", "calibration": tmp_path / "camera.json",
            "neutral": None, "neutral_coverage": None}


def run_stage(out, inputs, item="sil", size=128):
    ctx = StageContext.for_test(B.STAGE, out, inputs=inputs, item=item,
                                settings={"render.texture_px": size})
    B.STAGE.run(ctx, B.Params())
    return out


def test_run_writes_outputs_deterministically(tmp_path):
    inputs = stage_inputs(tmp_path)
    a = run_stage(tmp_path / "a", inputs)
    b = run_stage(tmp_path / "b", inputs)
    for name in ("texture.exr", "texture.png", "coverage.png", "bake.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    report = json.loads((a / "bake.json").read_text())
    assert 0.3 < report["seen_fraction"] < 1
    assert report["inpainted_fraction"] > 0         # the hidden part, for the neutral viseme
    assert set(report["seen_fraction_by_part"]) == {"skin", "cavity"}
    tex = images.read_exr(a / "texture.exr")
    assert tex.shape == (128, 128, 3)
    # A second viseme with the same photo: what neither photo saw is inpainted again, not
    # copied from the neutral's own guesses; what it takes from the neutral (skin seen near
    # an occlusion edge) the neutral's photo saw.
    c = run_stage(tmp_path / "c", dict(inputs, neutral=a / "texture.exr",
                                        neutral_coverage=a / "coverage.png"), item="aa")
    rep_c = json.loads((c / "bake.json").read_text())
    assert rep_c["inpainted_fraction"] == report["inpainted_fraction"]
    cov_a, cov_c = (B.read_coverage(d / "coverage.png", 128) for d in (a, c))
    taken = cov_c == B.FROM_NEUTRAL
    assert taken.any() and np.all(cov_a[taken] == B.SEEN)


def test_unseen_texels_from_neutral_only_where_it_was_seen():
    v, f, uv, part = surface()
    cam = look_camera()
    photo = B.render_view(v, f, uv, f, pattern(128), cam)
    blind = np.zeros_like(photo)          # a viseme whose photo sees nothing useful ...
    neutral, ncov = B.bake_texture(photo, v, f, uv, f, cam, 64)
    far = v + np.array([5.0, 0.0, 0.0])   # ... because its mesh is out of the frame
    tex, cov = B.bake_texture(blind, far, f, uv, f, cam, 64, neutral,
                              neutral_seen=ncov == B.SEEN)
    assert np.array_equal(cov == B.FROM_NEUTRAL, ncov == B.SEEN)
    assert np.array_equal(cov == B.INPAINTED, ncov == B.INPAINTED)
    assert np.allclose(tex[ncov == B.SEEN], neutral[ncov == B.SEEN])


def _two_part_atlas(size=64, mouth_part=1):
    """Two parts, two charts side by side: part `mouth_part` on u in [0, 0.45], part 0 (skin)
    on [0.45, 1]. Returns (raster, texel codes (p,), code per texel (size, size), 255 outside,
    column index per texel (size, size))."""
    uv = np.array([[0, 0], [0.45, 0], [0.45, 1], [0, 1], [0.45, 0], [1, 0], [1, 1], [0.45, 1]],
                  np.float32)
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]], np.int32)
    part = np.array([mouth_part] * 4 + [0] * 4, np.uint8)
    raster = B.rasterise_atlas(uv, faces, size)
    codes = B.texel_parts(raster, faces, part)
    code = np.full(size * size, 255, np.uint8)
    code[raster.texel] = codes
    return raster, codes, code.reshape(size, size), np.arange(size)[None, :].repeat(size, 0)


def test_inpainting_stays_within_a_part():
    """Unseen texels of a part take colour from that part's seen texels, not from the chart of
    another part packed next to it (teeth beside skin in the atlas)."""
    size = 64
    raster, codes, code, col = _two_part_atlas(size)
    texture = np.zeros((size, size, 3), np.float32)
    known = np.zeros((size, size), bool)
    known[(code == 1) & (col < 12)] = True     # part 1 seen on its left side only: white
    texture[known] = 0.9
    skin = code == 0                           # part 0 (skin) seen everywhere: dark red
    known[skin] = True
    texture[skin] = (0.3, 0.05, 0.05)
    filled, done = B._inpaint_by_part(texture, known, raster, codes)
    hole = (code == 1) & (col >= 12)
    assert done[hole].all()
    assert np.allclose(filled[hole], 0.9, atol=1e-5)       # white, not pink
    assert np.array_equal(filled[known], texture[known])
    glob = B.pull_push(texture, known)
    assert np.abs(glob[hole] - 0.9).max() > 0.1            # the global fill would mix them


def test_coverage_png_matches_the_bake(tmp_path):
    """coverage.png holds the same codes, texel for texel, as bake_texture returns (row 0 =
    top, like the texture); a 2-D array handed to OpenImageIO used to come out scrambled."""
    import OpenImageIO as oiio

    inputs = stage_inputs(tmp_path)
    out = run_stage(tmp_path / "a", inputs)
    v, f, uv, part = surface()
    photo = images.read_exr(inputs["photo"])
    _, coverage = B.bake_texture(photo, v, f, uv, f, look_camera(), 128, part=part)
    read = oiio.ImageBuf(str(out / "coverage.png")).get_pixels(oiio.UINT8)
    assert read.shape == (128, 128, 1)
    assert np.array_equal(read[..., 0], coverage)
    assert not np.array_equal(coverage, coverage.T)     # the check can tell a transpose


def test_photo_size_must_match_calibration(tmp_path):
    inputs = stage_inputs(tmp_path, photo_size=200)
    with pytest.raises(InputError, match="200x200 px, but camera.json says 320x320"):
        run_stage(tmp_path / "out", inputs)


def test_missing_calibration_file_is_an_input_error(tmp_path):
    inputs = stage_inputs(tmp_path)
    with pytest.raises(InputError, match="calibration is not set"):
        run_stage(tmp_path / "out", dict(inputs, calibration=None))


def test_part_boundaries_are_edges_even_without_a_depth_jump():
    """The cavity joins the lips without a step in depth; where the depth buffer's nearest part
    changes is an edge all the same, `margin_px` wide on either side."""
    zbuf = np.full((20, 30), 0.5, np.float32)
    labels = np.zeros((20, 30), np.int16)
    labels[:, 15:] = 4
    assert not B.widen(B.edge_pixels(zbuf, 0.004), 2).any()
    edges = B.widen(B.edge_pixels(zbuf, 0.004, labels), 2)
    assert edges[:, 12:18].all()
    assert not edges[:, :12].any() and not edges[:, 18:].any()


def test_a_part_seen_only_near_edges_takes_the_median_of_those_samples():
    """Teeth seen only in a band between the lip and the cavity: their samples are not used as
    texels, but their median (robust to the lip and cavity colours mixed in) fills the part."""
    size = 64
    raster, codes, code, col = _two_part_atlas(size)
    texture = np.zeros((size, size, 3), np.float32)
    skin = code == 0
    texture[skin] = (0.3, 0.05, 0.05)
    weak = (code == 1) & (col < 12)
    texture[weak] = 0.9
    texture[weak & (col < 3)] = (0.3, 0.05, 0.05)      # a quarter of them took the lip's colour
    filled, done = B._inpaint_by_part(texture, skin.copy(), raster, codes, weak)
    teeth = code == 1
    assert done[teeth].all()
    assert np.allclose(filled[teeth], 0.9, atol=1e-5)
    # Without the near-edge samples the part is left to the global fill: the lip's colour.
    _, left = B._inpaint_by_part(texture, skin.copy(), raster, codes)
    assert not left[teeth].any()


def test_teeth_just_behind_closed_lips_are_not_seen():
    """A teeth plate 1-1.5 mm behind the skin (within the depth tolerance, as the teeth sit
    behind closed lips): with the parts known, none of its texels is seen (the photo there
    shows the lips); the depth test alone took them as seen, in the lips' colour."""
    v, f, uv, part = surface(occluder=False)
    n = len(v)
    plate = np.array([[-0.01, -0.01, -0.4815], [0.01, -0.01, -0.4815], [-0.01, 0.01, -0.4815],
                      [0.01, 0.01, -0.4815]])
    v = np.r_[v, plate]
    uv = np.r_[uv, [[0.7, 0.3], [0.95, 0.3], [0.7, 0.55], [0.95, 0.55]]].astype(np.float32)
    f = np.r_[f, [[n, n + 2, n + 1], [n + 1, n + 2, n + 3]]].astype(np.int32)
    part = np.r_[part, np.full(4, 1, np.uint8)]
    cam = look_camera()
    photo = np.full((cam.height, cam.width, 3), 0.5, np.float32)
    raster = B.rasterise_atlas(uv, f, 128)
    teeth = raster.texel[B.texel_parts(raster, f, part) == 1]
    assert len(teeth) > 100
    _, with_parts = B.bake_texture(photo, v, f, uv, f, cam, 128, part=part)
    _, depth_only = B.bake_texture(photo, v, f, uv, f, cam, 128)
    assert (with_parts.reshape(-1)[teeth] == B.SEEN).sum() == 0
    assert (depth_only.reshape(-1)[teeth] == B.SEEN).mean() > 0.5


def test_skin_keeps_its_own_photo_closer_to_an_edge_than_the_mouth_parts_do():
    """A sheet whose right half is cavity: the part boundary is an edge. Skin texels between
    the skin margin (0.5 mm) and the mouth's (2 mm) from it are this photo's, not the
    neutral's (the lips' rim is fitted to the lips' edges, so their colour is theirs); cavity
    texels as near are left to the cavity's fill, as the teeth's colour bleeds there."""
    v, f, uv, part = surface(grid=96, occluder=False)
    part = np.where(v[:, 0] > 1e-9, 4, 0).astype(np.uint8)
    cam = look_camera(size=640)
    photo = np.full((cam.height, cam.width, 3), 0.5, np.float32)
    size = 256
    neutral = np.full((size, size, 3), 0.2, np.float32)
    tex, cov = B.bake_texture(photo, v, f, uv, f, cam, size, neutral,
                              neutral_seen=np.ones((size, size), bool), part=part)
    raster = B.rasterise_atlas(uv, f, size)
    x = (v[f[raster.tri]][..., 0] * raster.bary).sum(axis=1)       # each texel's x on the sheet
    codes = B.texel_parts(raster, f, part)
    cov = cov.reshape(-1)[raster.texel]
    from_edge = np.abs(x - x[codes == 0].max())
    band = (from_edge > 0.001) & (from_edge < 0.0017)
    skin_band, cavity_band = band & (codes == 0), band & (codes == 4)
    assert skin_band.sum() > 20 and cavity_band.sum() > 20
    assert np.mean(cov[skin_band] == B.SEEN) > 0.9
    assert np.all(cov[cavity_band] != B.SEEN)
    sheet_y = (v[f[raster.tri]][..., 1] * raster.bary).sum(axis=1)
    inside = (np.abs(x) < 0.07) & (np.abs(sheet_y) < 0.07)     # clear of the sheet's outline
    assert np.all(cov[(from_edge > 0.004) & inside] == B.SEEN)


def test_outline_pixels_ring_the_mesh_but_not_its_holes():
    """A disc of depth with a hole in it: the pixels within the margin of the disc's outer edge
    are its outline, the hole's rim (the eyes' openings) is not."""
    yy, xx = np.mgrid[:64, :64]
    r = np.hypot(yy - 31.5, xx - 31.5)
    zbuf = np.where(r < 25, 0.5, np.inf).astype(np.float32)
    zbuf[(np.abs(yy - 31.5) < 3) & (np.abs(xx - 31.5) < 3)] = np.inf
    ring = B.outline_pixels(zbuf, 2)
    assert ring[r < 25].any() and not ring[r >= 25].any()
    assert ring[(r > 22.5) & (r < 24.5)].all()
    assert not ring[(r > 5) & (r < 21)].any()


def test_texels_at_the_mesh_outline_are_not_seen():
    """The sheet's texels within outline_margin_m of its edge in the photo are left unseen (the
    backdrop past a fit's edge), the rest seen as before."""
    v, f, uv, part = surface(occluder=False)
    cam = look_camera()
    photo = np.full((cam.height, cam.width, 3), 0.5, np.float32)
    _, cov = B.bake_texture(photo, v, f, uv, f, cam, 128, params=B.Params(outline_margin_m=0.0))
    _, cov_m = B.bake_texture(photo, v, f, uv, f, cam, 128, params=B.Params(outline_margin_m=0.004))
    raster = B.rasterise_atlas(uv, f, 128)
    xy = (v[f[raster.tri]][..., :2] * raster.bary[..., None]).sum(axis=1)
    to_edge = 0.08 - np.abs(xy).max(axis=1)                 # the sheet spans +-8 cm
    seen, seen_m = (c.reshape(-1)[raster.texel] == B.SEEN for c in (cov, cov_m))
    assert seen[to_edge < 0.002].mean() > 0.9
    assert not seen_m[to_edge < 0.002].any()
    assert seen_m[to_edge > 0.008].all()


@pytest.mark.parametrize("mouth_part, expected", [(1, 0.9), (4, 0.03)])
def test_the_cavity_seen_beside_the_teeth_takes_its_darker_samples(mouth_part, expected):
    """A part seen only near edges, three fifths of its samples the white of the teeth beside
    it: teeth take the white, the cavity (the mouth's unlit back) the dark of the rest; the
    median of all of them had made the demo's SS cavity white and nn's lip-red."""
    size = 64
    raster, codes, code, col = _two_part_atlas(size, mouth_part)
    texture = np.zeros((size, size, 3), np.float32)
    skin = code == 0
    texture[skin] = (0.3, 0.05, 0.05)
    inside = code == mouth_part
    weak = inside & (col < 15)
    texture[weak] = 0.03
    texture[weak & (col < 9)] = 0.9
    assert 0.5 < (weak & (col < 9)).sum() / weak.sum() < 0.7
    filled, done = B._inpaint_by_part(texture, skin.copy(), raster, codes, weak)
    assert done[inside].all()
    assert np.allclose(filled[inside], expected, atol=1e-5)


def _portrait(h=120, w=160, seed=0):
    """A grey backdrop (0.16, a little noise) with a skin-coloured ellipse, a grey spot inside
    it, and a chart: a dark frame ringing a patch of the backdrop's own grey."""
    rng = np.random.default_rng(seed)
    photo = 0.16 + rng.normal(0, 0.002, (h, w, 3)).astype(np.float32)
    yy, xx = np.mgrid[:h, :w]
    face = ((yy - 60) / 45) ** 2 + ((xx - 60) / 35) ** 2 < 1
    photo[face] = (0.45, 0.25, 0.2)
    photo[(np.abs(yy - 60) < 3) & (np.abs(xx - 50) < 3)] = 0.16      # grey inside the face
    frame = (np.abs(yy - 60) < 20) & (np.abs(xx - 130) < 15)
    photo[frame] = 0.03
    patch = (np.abs(yy - 60) < 10) & (np.abs(xx - 130) < 6)
    photo[patch] = 0.16
    return photo, face, frame


def test_backdrop_is_the_borders_plain_colour_reached_from_the_border():
    """The backdrop is where the border's grey reaches: not the face, not a grey spot inside
    it, not the chart's grey patch ringed by its dark frame; on a coarser depth image too."""
    photo, face, frame = _portrait()
    back = B.backdrop_pixels(photo, photo.shape[:2], 1.0)
    assert np.array_equal(back, ~face & ~frame)
    half = B.backdrop_pixels(photo, (60, 80), 0.5)
    assert half.shape == (60, 80)
    assert np.array_equal(half, back[::2, ::2])


def test_a_border_that_is_no_plain_backdrop_marks_nothing():
    photo, _, _ = _portrait()
    rng = np.random.default_rng(1)
    photo[:, :12] = rng.random((photo.shape[0], 12, 3))       # a room at the left edge
    assert not B.backdrop_pixels(photo, photo.shape[:2], 1.0).any()


def test_texels_over_the_photos_backdrop_are_not_seen():
    """The fitted sheet reaches past the person: where the photo shows the backdrop over it
    (its right eighth), its texels are left unseen instead of taking the backdrop's grey (the
    demo's chin tip); the rest is seen, and the step can be turned off (then the outline's
    1 mm blind margin applies instead)."""
    v, f, uv, part = surface(occluder=False)
    cam = look_camera()
    photo = B.render_view(v, f, uv, f, pattern(128), cam)
    zbuf, _, _ = B.depth_buffer(v, f, cam, 1024)
    past = f[np.all(v[f][..., 0] > 0.06, axis=1)]
    band, _, _ = B.depth_buffer(v, past, cam, 1024)
    photo[~np.isfinite(zbuf) | np.isfinite(band)] = 0.16
    _, cov = B.bake_texture(photo, v, f, uv, f, cam, 128)
    _, cov_off = B.bake_texture(photo, v, f, uv, f, cam, 128,
                                params=B.Params(backdrop_from_border=False))
    raster = B.rasterise_atlas(uv, f, 128)
    x = (v[f[raster.tri]][..., 0] * raster.bary).sum(axis=1)
    seen, seen_off = (c.reshape(-1)[raster.texel] == B.SEEN for c in (cov, cov_off))
    over = (x > 0.065) & (x < 0.075)            # clear of the sheet's outline at 0.08
    assert seen_off[over].mean() > 0.9
    assert seen[over].mean() < 0.02
    assert seen[(x < 0.05) & (x > -0.05)].mean() > 0.95
    # With the backdrop found, the outline keeps no blind margin: the sheet's left edge, over
    # the person in the photo, is seen to its last 2 mm.
    edge = x < -0.078
    assert edge.sum() > 20 and seen[edge].mean() > 0.9 and seen_off[edge].mean() < 0.1


def test_texels_from_the_neutral_meet_this_photos_light():
    """The neutral photo was taken a little darker (its texture 0.02 under this one's): the
    texels this photo does not see and takes from the neutral are lifted to this photo's light
    from the skin both saw, instead of a darker patch (the demo: FF +0.5, TH +0.2 dB)."""
    _, _, truth, _ = bake_scene(occluder=False)
    dark = np.clip(truth - 0.02, 0.0, None).astype(np.float32)
    tex, cov, truth, _ = bake_scene(neutral=dark)
    taken = cov == B.FROM_NEUTRAL
    assert taken.sum() > 100
    assert np.abs(tex[taken] - truth[taken]).mean() < 0.006        # the raw neutral: 0.02
    assert np.abs(dark[taken] - truth[taken]).mean() > 0.019


def test_the_cavitys_first_ring_is_baked_as_the_lips_inner_side():
    """The faces from the inner-lip loop into the mouth are the lips' inner side, which the
    person's lips have too (lip-red, not the mouth's dark back): baked as skin, from the photo
    or the lips beside them; the rest of the cavity, the teeth and the tongue keep their part.
    (Baked as cavity, from a camera lower than the scanner they showed as a dark band under the
    upper lip and dark wedges at the mouth's corners: the demo's E gained 2.5 dB.)"""
    from visemesh.registration.generic_face import CAVITY, SKIN, generic_face
    t = generic_face()
    faces, part = np.asarray(t["faces"]), np.asarray(t["part"])
    codes = part[faces]
    ring = (codes.min(axis=1) == SKIN) & (codes.max(axis=1) == CAVITY)
    deep = codes.min(axis=1) == CAVITY
    assert ring.sum() >= 20 and deep.sum() >= 100
    got = B.face_parts(faces, part)
    assert np.all(got[ring] == SKIN)
    assert np.all(got[deep] == CAVITY)
    others = ~ring
    assert np.array_equal(got[others], codes[others].max(axis=1))
