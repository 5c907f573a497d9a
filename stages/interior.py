"""Mouth interior: place the template's teeth, tongue and cavity for one fitted viseme.

The paper's mouth-interior wireframes "deform and move with the mouth vertices of the face
model". Here:

* upper teeth move rigidly with the head: the similarity (Umeyama 1991) that takes the template's
  upper-face skin vertices (above the nose base) to their fitted positions;
* lower teeth and tongue move rigidly with the jaw: the similarity of the chin vertices (between
  the lower lip and the chin landmark, iBUG 8);
* the cavity is bound to the inner-lip vertices: each cavity vertex takes the displacement of
  the lip loop interpolated by inverse distance, faded with depth into a blend of the head and
  jaw motions, so the pouch follows the lips and stays attached to them;
* finally teeth that would stand in front of the fitted lips are pushed back along the head's
  -z axis until they clear the skin by `clearance_m` (the "no teeth through the lips" rule).

Pure functions only; `fit` calls `place_interior`.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .formats import Points
from .generic_face import CAVITY, LOWER_TEETH, SKIN, TONGUE, UPPER_TEETH


def _umeyama(src: Points, dst: Points) -> tuple[float, np.ndarray, np.ndarray]:
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    u, sig, vt = np.linalg.svd(b.T @ a)
    d = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2, 2] = -1.0
    rot = u @ d @ vt
    s = float(np.trace(np.diag(sig) @ d) / (a ** 2).sum())
    return s, rot, mu_d - s * rot @ mu_s


def regions(template_vertices: Points, part: np.ndarray, landmarks: np.ndarray):
    """(upper (n,) bool, jaw (n,) bool): skin vertices that move with the head / the jaw."""
    v = template_vertices
    lm = v[landmarks]
    up = lm[27] - lm[8]
    up /= np.linalg.norm(up)
    side = lm[16] - lm[0]
    side -= (side @ up) * up
    side /= np.linalg.norm(side)
    h = (v - lm[33]) @ up
    skin = part == SKIN
    upper = skin & (h > 0.004)
    h_lip = (lm[57] - lm[33]) @ up
    h_chin = (lm[8] - lm[33]) @ up
    lateral = np.abs((v - lm[57]) @ side)
    half_mouth = 0.5 * abs((lm[54] - lm[48]) @ side)
    jaw = skin & (h < h_lip - 0.004) & (h > h_chin + 0.003) & (lateral < 1.2 * half_mouth)
    return upper, jaw


def skin_front_depth(skin_v: Points, skin_f: np.ndarray, query: Points, axis: np.ndarray,
                     up: np.ndarray) -> np.ndarray:
    """Height along `axis` of the front-most skin triangle covering each query point when
    seen along `axis` (-inf where no triangle covers it: the mouth opening)."""
    side = np.cross(up, axis)
    to2 = np.stack([side, up], axis=1)             # (3, 2) projection onto the image plane
    tri = skin_v[skin_f]
    t2 = tri @ to2
    qd = query @ to2
    depth = np.full(len(query), -np.inf)
    cent = t2.mean(1)
    radius = np.linalg.norm(t2 - cent[:, None], axis=2).max()
    tree = cKDTree(cent)
    for qi, cand in enumerate(tree.query_ball_point(qd, radius * 1.01)):
        if not cand:
            continue
        c = np.asarray(cand)
        a, b, cc = t2[c, 0], t2[c, 1], t2[c, 2]
        v0, v1, v2 = b - a, cc - a, qd[qi] - a
        den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
        ok = np.abs(den) > 1e-18
        den = np.where(ok, den, 1.0)
        l1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
        l2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
        inside = ok & (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1)
        if inside.any():
            z = (tri[c] @ axis)
            zq = z[:, 0] + l1 * (z[:, 1] - z[:, 0]) + l2 * (z[:, 2] - z[:, 0])
            depth[qi] = zq[inside].max()
    return depth


def place_interior(template: dict, fitted_skin_full: Points, mouth_loop: np.ndarray | None,
                   clearance_m: float = 0.0008) -> tuple[Points, dict]:
    """Move the interior parts of `template` to follow the fitted skin.

    template         : template.npz arrays (vertices, faces, part, landmarks).
    fitted_skin_full : (n, 3) all template vertices with the skin ones already fitted (interior
                       rows are ignored).
    mouth_loop       : the inner-lip vertex loop the cavity is bound to (None: nearest skin
                       boundary vertices).
    Returns (vertices (n, 3) float64, report {"pushed_back_m": {...}, "poking_vertices": int}).
    """
    tv = np.asarray(template["vertices"], np.float64)
    part = np.asarray(template["part"])
    lm = np.asarray(template["landmarks"])
    out = np.array(fitted_skin_full, np.float64, copy=True)
    report = {"pushed_back_m": {}, "poking_vertices": 0}
    if not np.any(part != SKIN):
        return out, report
    upper, jaw = regions(tv, part, lm)
    s_h, r_h, t_h = _umeyama(tv[upper], out[upper])
    s_j, r_j, t_j = _umeyama(tv[jaw], out[jaw])
    head = lambda x: s_h * x @ r_h.T + t_h           # noqa: E731
    jawf = lambda x: s_j * x @ r_j.T + t_j           # noqa: E731
    for code, move in ((UPPER_TEETH, head), (LOWER_TEETH, jawf), (TONGUE, jawf)):
        m = part == code
        out[m] = move(tv[m])
    cav = part == CAVITY
    if cav.any():
        loop = np.asarray(mouth_loop) if mouth_loop is not None else None
        if loop is None or len(loop) == 0:
            loop = np.where(part == SKIN)[0]
        d = np.linalg.norm(tv[cav][:, None, :] - tv[loop][None, :, :], axis=2)
        w = 1.0 / np.maximum(d, 1e-4) ** 2
        w /= w.sum(1, keepdims=True)
        lip_shift = w @ (out[loop] - tv[loop])
        dmin = d.min(1)
        fade = np.clip(dmin / 0.02, 0.0, 1.0)[:, None]   # 0 at the lips, 1 from 20 mm back
        lm_v = tv[lm]
        up_t = lm_v[27] - lm_v[8]
        up_t /= np.linalg.norm(up_t)
        below = ((tv[cav] - lm_v[62]) @ up_t < 0).astype(float)[:, None]
        rigid = (1 - below) * head(tv[cav]) + below * jawf(tv[cav])
        out[cav] = (1 - fade) * (tv[cav] + lip_shift) + fade * rigid
    # No teeth in front of the lips: push each teeth group back along the head's -z.
    skin_f = template["faces"][np.all(part[template["faces"]] == SKIN, axis=1)]
    axis = r_h @ np.array([0.0, 0.0, 1.0])
    up = r_h @ np.array([0.0, 1.0, 0.0])
    for code in (UPPER_TEETH, LOWER_TEETH):
        m = np.where(part == code)[0]
        if len(m) == 0:
            continue
        front = skin_front_depth(out, skin_f, out[m], axis, up)
        excess = (out[m] @ axis) - (front - clearance_m)
        push = float(max(excess[np.isfinite(front)].max(initial=0.0), 0.0))
        out[m] -= push * axis
        report["pushed_back_m"][str(code)] = push
    for code in (UPPER_TEETH, LOWER_TEETH):
        m = np.where(part == code)[0]
        front = skin_front_depth(out, skin_f, out[m], axis, up)
        covered = np.isfinite(front)       # in the opening, teeth may show: that is not poking
        report["poking_vertices"] += int(np.sum(covered & (out[m] @ axis > front - 1e-6)))
    return out, report
