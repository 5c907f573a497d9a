"""Mouth interior: place the template's teeth, tongue and cavity for one fitted viseme.

The paper's mouth-interior wireframes "deform and move with the mouth vertices of the face
model". Here:

* upper teeth move rigidly with the head: the similarity (Umeyama 1991) that takes the template's
  upper-face skin vertices (above the nose base) to their fitted positions;
* lower teeth and tongue move rigidly with the jaw. In the neutral (the rest pose) every row
  follows the head, at the template's height under its own inner lip (the upper row also at
  the template's depth behind it); in every other viseme
  the neutral's lower row and tongue turn about a hinge level with iBUG 0/16 and 8 cm behind
  the lips, by the angle that lays the neutral's chin onto this viseme's fitted skin
  (`jaw_angle`), then follow the head's motion since the neutral;
* the cavity is bound to the inner-lip vertices: each cavity vertex takes the displacement of
  the lip loop interpolated by inverse distance, faded with depth into a blend of the head and
  jaw motions, so the pouch follows the lips and stays attached to them;
* given the viseme's scan, the parts are then moved to where the scanner saw them through the
  opening (`fit_to_scan`): scan points inside the fitted inner-lip loop and behind the lips are
  the teeth, tongue and cavity of the person. First each rigid part takes the shift in the
  head's midsagittal plane that its rays agree with best (`visibility_shift`: a point seen
  behind the part on its ray says the part is not there, a point on its surface says it is),
  never out in front of the skin; on the demo's open visemes 85-244 rays went through the
  generic tongue before, 0-15 after. Then, seen along the head's forward axis, each such point
  is compared with the front-most teeth/tongue surface over it; each teeth row and the tongue
  moves rigidly along the axis by the median depth difference of the points it covers (a few
  rounds, capped; not a lower row or tongue seen nowhere, whose nearest points are the back of
  the mouth: it keeps the rays' place), and the cavity's vertices behind the opening take the
  depth of the points that no tooth or tongue explains (the back of the mouth), so what the
  photo shows through the opening lands on a surface at the right depth when bake projects
  it. Cavity vertices are kept behind the teeth and tongue, so that the pouch's roof does not
  hide the upper teeth;
* the upper row's depth comes from what the scanner saw first just under the upper inner lip
  (`align_upper_row`): the incisors' fronts, compared along the scanner's rays; matching the
  nearest surface does not move a row that starts a centimetre in front of them; then its
  sides are bent forward or back to the crowns seen in columns across the opening
  (`align_arch`: people's dental arches curve back at different rates);
* finally teeth and tongue that would stand in front of the fitted lips are pushed back along
  the head's -z axis until they clear the skin by `clearance_m` (the "no teeth through the
  lips" rule; the tongue's tip otherwise came out under the lower lip), and so is each cavity
  vertex that would (`behind_skin`; the pouch bends, so vertex by vertex).

Pure functions only; `visemesh.registration.fit` calls `place_interior`. The scan's part is
`visemesh.registration.interior_scan`, the view geometry `visemesh.registration.mouth_view`,
the hinge `visemesh.registration.jaw`.
"""

from __future__ import annotations

import numpy as np

from visemesh.formats import Points
from visemesh.geometry.mesh import mesh_query, umeyama
from visemesh.registration.generic_face import CAVITY, LOWER_TEETH, SKIN, TONGUE, UPPER_TEETH
from visemesh.registration.interior_scan import fit_to_scan
from visemesh.registration.jaw import hinge, jaw_angle, jaw_pivot
from visemesh.registration.mouth_view import behind_skin, in_front_of_skin
from visemesh.registration.regions import head_and_jaw_regions, skin_submesh


def place_interior(
    template: dict,
    fitted_skin_full: Points,
    mouth_loop: np.ndarray | None,
    clearance_m: float = 0.0008,
    scan: Points | None = None,
    scanner_m: np.ndarray | None = None,
    reference: Points | None = None,
) -> tuple[Points, dict]:
    """Move the interior parts of `template` to follow the fitted skin.

    template         : template.npz arrays (vertices, faces, part, landmarks).
    fitted_skin_full : (n, 3) all template vertices with the skin ones already fitted (interior
                       rows are ignored).
    mouth_loop       : the inner-lip vertex loop the cavity is bound to (None: nearest skin
                       boundary vertices).
    scan             : (N, 3) this viseme's scan points, metres, or None: given, the parts are
                       moved to the depths it saw through the opening (`fit_to_scan`).
    scanner_m        : (3,) where the scanner stood (scanner.json), None: the scanner frame's
                       origin.
    reference        : (n, 3) the neutral viseme's fitted vertices, interior included, or None
                       when this is the neutral.

    The neutral is the rest pose: its teeth and tongue follow the head (a similarity of the
    upper face from the template), moved so that each row keeps the template's height under
    its lip, and the upper row its depth behind it as well. Every other viseme moves the
    neutral's interior: the upper row with the head's motion since the neutral, the lower row
    and tongue with a hinge whose angle lays the neutral's chin onto this fit's skin
    (`jaw_angle`). Comparing two fits of the same face measures motion only; comparing the
    template's chin with a fitted one also measured the difference in shape as a jaw rotation,
    and put the lower teeth 10-20 mm too high.
    Returns (vertices (n, 3) float64, report {"pushed_back_m": {...}, "poking_vertices": int,
    "jaw_deg": float}).
    """
    tv = np.asarray(template["vertices"], np.float64)
    part = np.asarray(template["part"])
    lm = np.asarray(template["landmarks"])
    out = np.array(fitted_skin_full, np.float64, copy=True)
    report = {"pushed_back_m": {}, "poking_vertices": 0}
    if not np.any(part != SKIN):
        return out, report
    upper, jaw = head_and_jaw_regions(tv, part, lm)
    s_h, r_h, t_h = umeyama(tv[upper], out[upper])  # template -> this fit
    up = r_h @ np.array([0.0, 1.0, 0.0])
    axis = r_h @ np.array([0.0, 0.0, 1.0])  # the head's forward
    if reference is None:
        rest = tv
        head = lambda x: s_h * x @ r_h.T + t_h  # noqa: E731
        # Each row keeps the template's height under its lip: the upper row under the upper
        # inner lip (iBUG 62), the lower row and tongue under the lower one (66). The upper
        # row also keeps its depth behind that lip: placed by the upper face alone, the demo
        # subject's row came 7 mm further forward against its lips than the template's (lips
        # and skull sit differently from person to person), and the visemes whose scans see
        # no teeth kept it there. (The lower row's depth from its lip as well cost DD and kk
        # 1.9 and 3.6 dB of fidelity: dropped.)
        along = lambda d: float(d @ up) * up + float(d @ axis) * axis  # noqa: E731
        upper_drop = along(out[lm[62]] - head(tv[lm[62]]))
        lower_drop = float((out[lm[66]] - head(tv[lm[66]])) @ up) * up
        headf = lambda x: head(x) + upper_drop  # noqa: E731
        jawf = lambda x: head(x) + lower_drop  # noqa: E731
        report["jaw_deg"] = 0.0
    else:
        rest = np.asarray(reference, np.float64)
        s_r, r_r, t_r = umeyama(tv[upper], rest[upper])  # template -> neutral fit
        s_m, r_m, t_m = umeyama(rest[upper], out[upper])  # neutral fit -> this fit
        headf = lambda x: s_m * x @ r_m.T + t_m  # noqa: E731
        pivot, side = jaw_pivot(rest, lm, s_r, r_r)
        skin_ids, skin_sub_f = skin_submesh(template)
        back = (out[skin_ids] - t_m) @ r_m / s_m  # this skin, in the neutral's frame
        distance_to_skin = mesh_query(back, skin_sub_f)
        theta = jaw_angle(rest[jaw], lambda x: distance_to_skin(x)[0], pivot, side)
        turn = hinge(theta, pivot, side)
        jawf = lambda x: headf(turn(x))  # noqa: E731
        report["jaw_deg"] = round(float(np.degrees(theta)), 3)
    for code, move in ((UPPER_TEETH, headf), (LOWER_TEETH, jawf), (TONGUE, jawf)):
        m = part == code
        out[m] = move(rest[m])
    cav = part == CAVITY
    if cav.any():
        loop = np.asarray(mouth_loop) if mouth_loop is not None else None
        if loop is None or len(loop) == 0:
            loop = np.where(part == SKIN)[0]
        d = np.linalg.norm(tv[cav][:, None, :] - tv[loop][None, :, :], axis=2)
        w = 1.0 / np.maximum(d, 1e-4) ** 2
        w /= w.sum(1, keepdims=True)
        dmin = d.min(1)
        fade = np.clip(dmin / 0.02, 0.0, 1.0)[:, None]  # 0 at the lips, 1 from 20 mm back
        lm_v = tv[lm]
        up_t = lm_v[27] - lm_v[8]
        up_t /= np.linalg.norm(up_t)
        below = ((tv[cav] - lm_v[62]) @ up_t < 0).astype(float)[:, None]
        rigid = (1 - below) * headf(rest[cav]) + below * jawf(rest[cav])
        if reference is None:
            lip_shift = w @ (out[loop] - tv[loop])
            out[cav] = (1 - fade) * (tv[cav] + lip_shift) + fade * rigid
        else:
            lip_shift = w @ (out[loop] - headf(rest[loop]))
            out[cav] = rigid + (1 - fade) * lip_shift
    skin_f = template["faces"][np.all(part[template["faces"]] == SKIN, axis=1)]
    if scan is not None and mouth_loop is not None and len(mouth_loop) > 2:
        out, report["scan"] = fit_to_scan(
            out,
            np.asarray(template["faces"]),
            part,
            np.asarray(mouth_loop),
            np.asarray(scan, np.float64),
            axis,
            up,
            np.zeros(3) if scanner_m is None else np.asarray(scanner_m, np.float64),
            upper_lip=int(lm[62]) if lm[62] >= 0 else None,
        )
    # No teeth or tongue in front of the lips: push each back along the head's -z (the tongue
    # too: on the demo it stood 6-59 vertices out through the lower lip and chin, in every
    # viseme, the neutral's included).
    for code in (UPPER_TEETH, LOWER_TEETH, TONGUE):
        m = np.where(part == code)[0]
        if len(m) == 0:
            continue
        front, excess = in_front_of_skin(out, m, skin_f, axis, up, clearance_m)
        push = float(max(excess.max(initial=0.0), 0.0))
        out[m] -= push * axis
        report["pushed_back_m"][str(code)] = push
        # The push runs along the view axis, so the skin in front of each tooth is the same.
        covered = np.isfinite(front)  # in the opening, teeth may show: that is not poking
        report["poking_vertices"] += int(np.sum(covered & (out[m] @ axis > front - 1e-6)))
    # Nor the cavity, vertex by vertex (it bends): bound to the lips, its pouch followed the
    # demo oh's rounded lips out through the skin under their corners (four dark specks in
    # every frame near oh) and FF's tucked lower lip (39 vertices, 2.5 mm out).
    out, report["cavity_pushed_back"] = behind_skin(
        out, np.where(part == CAVITY)[0], skin_f, axis, up, clearance_m
    )
    return out, report
