"""Baking a photo into the atlas: visibility, the neutral, fill per part, errors."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import InputError
from tests.visemesh.texture.helpers import look_camera, pattern, psnr, surface
from visemesh.texture.atlas import rasterise_atlas, texel_parts
from visemesh.texture.bake import (
    FROM_NEUTRAL,
    INPAINTED,
    NEUTRAL_OFFSET_MAX,
    OUTSIDE,
    SEEN,
    Params,
    bake_texture,
    render_view,
)
from visemesh.texture.visibility import depth_buffer


def bake_scene(size=128, occluder=True, neutral=None, cam=None):
    v, f, uv, part = surface(occluder=occluder)
    cam = cam or look_camera()
    truth = pattern(size)
    photo = render_view(v, f, uv, f, truth, cam)
    tex, cov = bake_texture(photo, v, f, uv, f, cam, size, neutral)
    return tex, cov, truth, (v, f, uv, part, cam)


def test_bake_recovers_the_ground_truth_texture():
    tex, cov, truth, _ = bake_scene(occluder=False)
    seen = cov == SEEN
    assert tex.shape == (128, 128, 3) and tex.dtype == np.float32 and cov.dtype == np.uint8
    assert seen.mean() > 0.5
    assert psnr(tex[seen], truth[seen]) > 30
    # Outside the charts everything is padded (no black that would bleed into mipmaps).
    assert (cov == OUTSIDE).any() and tex[cov == OUTSIDE].min() > 0.01


def test_occluded_texels_are_not_seen_and_come_from_neutral():
    _, cov_free, _, _ = bake_scene(occluder=False)
    neutral = np.full((128, 128, 3), 0.5, np.float32)
    tex, cov, truth, _ = bake_scene(neutral=neutral)
    # The plate hides part of the sheet: those texels are filled from the neutral texture.
    sheet = np.zeros((128, 128), bool)
    sheet[:, : int(0.62 * 128)] = True
    hidden = sheet & (cov_free == SEEN) & (cov == FROM_NEUTRAL)
    assert hidden.sum() > 100
    # the neutral's grey, shifted toward this photo's light by at most NEUTRAL_OFFSET_MAX
    assert np.abs(tex[cov == FROM_NEUTRAL] - 0.5).max() <= NEUTRAL_OFFSET_MAX + 1e-6
    seen = cov == SEEN
    assert psnr(tex[seen], truth[seen]) > 30  # no plate colour leaked onto the sheet


def test_texture_is_normalised_per_triangle_across_shapes():
    """A deformed viseme bakes into the same layout: a texel keeps its (s, t)."""
    v, f, uv, part = surface(occluder=False)
    cam = look_camera()
    truth = pattern(128)
    moved = v.copy()
    moved[:, 1] *= 1 + 0.5 * np.exp(-((v[:, 0] / 0.03) ** 2))  # stretch the middle vertically
    photo = render_view(moved, f, uv, f, truth, cam)
    tex, cov = bake_texture(photo, moved, f, uv, f, cam, 128)
    seen = cov == SEEN
    assert psnr(tex[seen], truth[seen]) > 30


def test_oblique_triangles_are_not_used():
    v, f, uv, _ = surface(occluder=False)
    cam = look_camera()
    photo = np.ones((cam.height, cam.width, 3), np.float32)
    _, cov = bake_texture(photo, v, f, uv, f, cam, 64)
    _, strict = bake_texture(photo, v, f, uv, f, cam, 64, params=Params(min_cos=0.995))
    # The sheet curves away at its sides: only the part facing the camera survives.
    assert 0 < (strict == SEEN).sum() < 0.8 * (cov == SEEN).sum()


def test_mismatched_atlas_is_an_input_error():
    v, f, uv, _ = surface(occluder=False)
    with pytest.raises(InputError, match="re-run uv_atlas"):
        bake_texture(np.zeros((320, 320, 3), np.float32), v, f, uv, f[:-1], look_camera(), 64)


def test_unseen_texels_from_neutral_only_where_it_was_seen():
    v, f, uv, part = surface()
    cam = look_camera()
    photo = render_view(v, f, uv, f, pattern(128), cam)
    blind = np.zeros_like(photo)  # a viseme whose photo sees nothing useful ...
    neutral, ncov = bake_texture(photo, v, f, uv, f, cam, 64)
    far = v + np.array([5.0, 0.0, 0.0])  # ... because its mesh is out of the frame
    tex, cov = bake_texture(blind, far, f, uv, f, cam, 64, neutral, neutral_seen=ncov == SEEN)
    assert np.array_equal(cov == FROM_NEUTRAL, ncov == SEEN)
    assert np.array_equal(cov == INPAINTED, ncov == INPAINTED)
    assert np.allclose(tex[ncov == SEEN], neutral[ncov == SEEN])


def test_teeth_just_behind_closed_lips_are_not_seen():
    """A teeth plate 1-1.5 mm behind the skin (within the depth tolerance, as the teeth sit
    behind closed lips): with the parts known, none of its texels is seen (the photo there
    shows the lips); the depth test alone took them as seen, in the lips' colour."""
    v, f, uv, part = surface(occluder=False)
    n = len(v)
    plate = np.array(
        [
            [-0.01, -0.01, -0.4815],
            [0.01, -0.01, -0.4815],
            [-0.01, 0.01, -0.4815],
            [0.01, 0.01, -0.4815],
        ]
    )
    v = np.r_[v, plate]
    uv = np.r_[uv, [[0.7, 0.3], [0.95, 0.3], [0.7, 0.55], [0.95, 0.55]]].astype(np.float32)
    f = np.r_[f, [[n, n + 2, n + 1], [n + 1, n + 2, n + 3]]].astype(np.int32)
    part = np.r_[part, np.full(4, 1, np.uint8)]
    cam = look_camera()
    photo = np.full((cam.height, cam.width, 3), 0.5, np.float32)
    raster = rasterise_atlas(uv, f, 128)
    teeth = raster.texel[texel_parts(raster, f, part) == 1]
    assert len(teeth) > 100
    _, with_parts = bake_texture(photo, v, f, uv, f, cam, 128, part=part)
    _, depth_only = bake_texture(photo, v, f, uv, f, cam, 128)
    assert (with_parts.reshape(-1)[teeth] == SEEN).sum() == 0
    assert (depth_only.reshape(-1)[teeth] == SEEN).mean() > 0.5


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
    tex, cov = bake_texture(
        photo, v, f, uv, f, cam, size, neutral, neutral_seen=np.ones((size, size), bool), part=part
    )
    raster = rasterise_atlas(uv, f, size)
    x = (v[f[raster.tri]][..., 0] * raster.bary).sum(axis=1)  # each texel's x on the sheet
    codes = texel_parts(raster, f, part)
    cov = cov.reshape(-1)[raster.texel]
    from_edge = np.abs(x - x[codes == 0].max())
    band = (from_edge > 0.001) & (from_edge < 0.0017)
    skin_band, cavity_band = band & (codes == 0), band & (codes == 4)
    assert skin_band.sum() > 20 and cavity_band.sum() > 20
    assert np.mean(cov[skin_band] == SEEN) > 0.9
    assert np.all(cov[cavity_band] != SEEN)
    sheet_y = (v[f[raster.tri]][..., 1] * raster.bary).sum(axis=1)
    inside = (np.abs(x) < 0.07) & (np.abs(sheet_y) < 0.07)  # clear of the sheet's outline
    assert np.all(cov[(from_edge > 0.004) & inside] == SEEN)


def test_texels_at_the_mesh_outline_are_not_seen():
    """The sheet's texels within outline_margin_m of its edge in the photo are left unseen (the
    backdrop past a fit's edge), the rest seen as before."""
    v, f, uv, part = surface(occluder=False)
    cam = look_camera()
    photo = np.full((cam.height, cam.width, 3), 0.5, np.float32)
    _, cov = bake_texture(photo, v, f, uv, f, cam, 128, params=Params(outline_margin_m=0.0))
    _, cov_m = bake_texture(photo, v, f, uv, f, cam, 128, params=Params(outline_margin_m=0.004))
    raster = rasterise_atlas(uv, f, 128)
    xy = (v[f[raster.tri]][..., :2] * raster.bary[..., None]).sum(axis=1)
    to_edge = 0.08 - np.abs(xy).max(axis=1)  # the sheet spans +-8 cm
    seen, seen_m = (c.reshape(-1)[raster.texel] == SEEN for c in (cov, cov_m))
    assert seen[to_edge < 0.002].mean() > 0.9
    assert not seen_m[to_edge < 0.002].any()
    assert seen_m[to_edge > 0.008].all()


def test_texels_over_the_photos_backdrop_are_not_seen():
    """The fitted sheet reaches past the person: where the photo shows the backdrop over it
    (its right eighth), its texels are left unseen instead of taking the backdrop's grey (the
    demo's chin tip); the rest is seen, and the step can be turned off (then the outline's
    1 mm blind margin applies instead)."""
    v, f, uv, part = surface(occluder=False)
    cam = look_camera()
    photo = render_view(v, f, uv, f, pattern(128), cam)
    zbuf, _, _ = depth_buffer(v, f, cam, 1024)
    past = f[np.all(v[f][..., 0] > 0.06, axis=1)]
    band, _, _ = depth_buffer(v, past, cam, 1024)
    photo[~np.isfinite(zbuf) | np.isfinite(band)] = 0.16
    _, cov = bake_texture(photo, v, f, uv, f, cam, 128)
    _, cov_off = bake_texture(
        photo, v, f, uv, f, cam, 128, params=Params(backdrop_from_border=False)
    )
    raster = rasterise_atlas(uv, f, 128)
    x = (v[f[raster.tri]][..., 0] * raster.bary).sum(axis=1)
    seen, seen_off = (c.reshape(-1)[raster.texel] == SEEN for c in (cov, cov_off))
    over = (x > 0.065) & (x < 0.075)  # clear of the sheet's outline at 0.08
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
    taken = cov == FROM_NEUTRAL
    assert taken.sum() > 100
    assert np.abs(tex[taken] - truth[taken]).mean() < 0.006  # the raw neutral: 0.02
    assert np.abs(dark[taken] - truth[taken]).mean() > 0.019
