"""The template's landmark groups and vertex regions, and its skin as a mesh of its own.

iBUG-68 index groups the fit uses (`JAW_LANDMARKS`, `STABLE_LANDMARKS`, `LIP_LANDMARKS`,
`INNER_LIP`, `OUTER_LIP`, `ACROSS_OPENING`, `LIP_MIRROR`), the template's own frame
(`TEMPLATE_AXES`), the skin's regions found from the landmarks of any template (`Regions`:
the upper face, the lips' falloff; `head_and_jaw_regions`: what moves with the head and with
the jaw), and the skin sub-mesh with its inner-lip loop (`skin_submesh`, `skin_mouth_loop`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from visemesh.formats import Points
from visemesh.registration.generic_face import SKIN

# the template's own frame: it faces +z with +y up (upper_face_axes carries these to each fit)
TEMPLATE_AXES = (np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]))
# iBUG-68 groups used by the fit
JAW_LANDMARKS = tuple(range(0, 17))  # the jaw line: on the template's outline
STABLE_LANDMARKS = tuple(range(17, 48))  # brows, nose, eyes: do not move with the mouth
LIP_LANDMARKS = tuple(range(48, 68))
INNER_LIP = tuple(range(60, 68))
OUTER_LIP = tuple(range(48, 60))
# each inner-lip landmark's partner across the mouth's opening (upper <-> lower lip)
ACROSS_OPENING = {61: 67, 62: 66, 63: 65, 65: 63, 66: 62, 67: 61}
_MIRROR_PAIRS = (
    (48, 54),
    (49, 53),
    (50, 52),
    (59, 55),
    (58, 56),
    (60, 64),
    (61, 63),
    (67, 65),
    (51, 51),
    (57, 57),
    (62, 62),
    (66, 66),
)
LIP_MIRROR = {**dict(_MIRROR_PAIRS), **{b: a for a, b in _MIRROR_PAIRS}}


@dataclass(frozen=True)
class Regions:
    """Vertex sets of the template's skin, found from its landmarks (any template)."""

    upper: np.ndarray  # (n,) bool: above the nose base: rigid across visemes
    lips: np.ndarray  # (n,) float in [0, 1]: 1 on the lips, falling to 0 at lip_radius
    lip_eval: np.ndarray  # (n,) bool: the lip region used for the lip error figures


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


def head_and_jaw_regions(template_vertices: Points, part: np.ndarray, landmarks: np.ndarray):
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
    # The jaw's patch is the soft tissue over the bony chin, the lowest quarter between the
    # lower lip and the chin point: nearer the lip the skin moves with the lips as much as with
    # the jaw (on the demo subject, fitting the whole lip-to-chin patch found half the true
    # opening angle).
    jaw = (
        skin
        & (h < h_chin + 0.25 * (h_lip - h_chin))
        & (h > h_chin - 0.004)
        & (lateral < 1.2 * half_mouth)
    )
    return upper, jaw
