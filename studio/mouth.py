"""The subject's mouth shapes, one per viseme, and the deformation of the face they drive.

A viseme is a few numbers (`MouthShape`): jaw rotation about the temporomandibular axis
(`JAW_PIVOT`), lip rounding (corners in, lips forward), spreading (corners out), upper-lip
raise, lower-lip tuck (FF), lip press (PP) and a tongue offset. `MOUTH_SHAPES` holds the
MPEG-4 inventory's; `deform` applies one to the rest positions of the subject's mesh (local
frame): the lips move, and the lower face, the lower teeth, the tongue and the floor of the
cavity ride with the jaw.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from studio.head import SHAPE, gauss, smoothstep
from visemesh.registration.generic_face import CAVITY, LOWER_TEETH, SKIN, TONGUE
from visemesh.speech.visemes import INVENTORIES


@dataclass(frozen=True)
class MouthShape:
    """One viseme's mouth: jaw in radians, the rest dimensionless 0..1 or metres."""

    jaw_rad: float = 0.0
    round: float = 0.0
    spread: float = 0.0
    upper_raise_m: float = 0.0
    lower_tuck: float = 0.0  # FF: lower lip up and back under the upper teeth
    press: float = 0.0  # PP: lips pressed together
    tongue_m: tuple[float, float] = (0.0, 0.0)  # tongue offset (up, forward)


# The OVR/MPEG-4 visemes: jaw opening, rounding and spreading after the usual descriptions
# (e.g. the Oculus viseme reference images); sil is the neutral, relaxed, closed mouth.
MOUTH_SHAPES: dict[str, MouthShape] = {
    "sil": MouthShape(),
    "PP": MouthShape(press=1.0),
    "FF": MouthShape(jaw_rad=0.05, lower_tuck=1.0, upper_raise_m=0.0015),
    "TH": MouthShape(jaw_rad=0.09, spread=0.2, tongue_m=(0.004, 0.016)),
    "DD": MouthShape(jaw_rad=0.10, spread=0.3, tongue_m=(0.006, 0.004)),
    "kk": MouthShape(jaw_rad=0.12, spread=0.25, tongue_m=(0.004, -0.004)),
    "CH": MouthShape(jaw_rad=0.08, round=0.55, upper_raise_m=0.002),
    "SS": MouthShape(jaw_rad=0.04, spread=0.65, upper_raise_m=0.002),
    "nn": MouthShape(jaw_rad=0.08, spread=0.15, tongue_m=(0.006, 0.002)),
    "RR": MouthShape(jaw_rad=0.08, round=0.5),
    "aa": MouthShape(jaw_rad=0.22, spread=0.2, upper_raise_m=0.002),
    "E": MouthShape(jaw_rad=0.14, spread=0.85, upper_raise_m=0.003),
    "ih": MouthShape(jaw_rad=0.10, spread=0.6, upper_raise_m=0.0015),
    "oh": MouthShape(jaw_rad=0.18, round=0.75),
    "ou": MouthShape(jaw_rad=0.07, round=1.0),
}
assert tuple(MOUTH_SHAPES) == INVENTORIES["mpeg4"]


JAW_PIVOT = np.array([0.0, -0.004, 0.006])  # temporomandibular axis, local (y, z used)


def mouth_shape(viseme: str) -> MouthShape:
    """The mouth shape of a viseme of the default inventory; KeyError names the valid ones."""
    try:
        return MOUTH_SHAPES[viseme]
    except KeyError:
        raise KeyError(
            f"no mouth shape for viseme {viseme!r}; the subject has {', '.join(MOUTH_SHAPES)}"
        ) from None


def deform(rest: np.ndarray, shape: MouthShape, topo: dict) -> np.ndarray:
    """Apply a mouth shape to rest positions (local frame)."""
    sh = SHAPE
    x, y, z = rest[:, 0].copy(), rest[:, 1].copy(), rest[:, 2].copy()
    part = topo["part"]
    skin = part == SKIN
    front = z > 0.02
    m, xc = sh.mouth_y, sh.mouth_half_width
    lips = gauss(x, y, 0.0, m, 0.030, 0.014) * front * skin
    lens = np.sqrt(np.clip(1 - (x / xc) ** 2, 0, 1))
    lower = topo["is_lower"]
    upper_side = skin & (y >= m) & ~lower
    # Lip shapes: corners in and lips forward (rounding), corners out and back (spreading).
    dx = x * (0.30 * shape.spread - 0.38 * shape.round) * gauss(x, y, 0, m, 0.030, 0.012) * front
    dz = (0.009 * shape.round - 0.002 * shape.spread - 0.0025 * shape.press) * lips
    dy = shape.upper_raise_m * lens * gauss(x, y, 0, m, 0.05, 0.007) * upper_side
    tuck = shape.lower_tuck * lens * lower
    # FF: the lower lip's edge rides up and back behind the upper lip's edge.
    near_lower = skin & (y < m + 1e-9) & front
    tuck_field = shape.lower_tuck * gauss(x, y, 0, m - 0.004, 0.022, 0.006) * near_lower
    dy += 0.002 * tuck_field + 0.001 * tuck
    dz -= 0.007 * tuck_field
    x, y, z = x + dx, y + dy, z + dz
    # Jaw: the lower face, lower teeth, tongue and the cavity's floor rotate about the TMJ axis.
    w = np.zeros(len(rest))
    below = skin & ((y < m) | lower) & front
    v_ramp = smoothstep(m, m - 0.028, rest[:, 1])
    lateral = smoothstep(0.075, 0.045, np.abs(rest[:, 0]))
    # Below the mouth line the lip's edge leads (lens across the slit) and the chin follows.
    w_skin = np.maximum(lens, v_ramp) * lateral
    w[below] = w_skin[below]
    w[part == LOWER_TEETH] = 1.0
    w[part == TONGUE] = 1.0
    cav = part == CAVITY
    w[cav] = smoothstep(m + 0.004, m - 0.008, rest[cav, 1])
    ang = shape.jaw_rad * w
    py, pz = JAW_PIVOT[1], JAW_PIVOT[2]
    ry, rz = y - py, z - pz
    ca, sa = np.cos(ang), np.sin(ang)
    y = py + ry * ca - rz * sa
    z = pz + ry * sa + rz * ca
    tng = part == TONGUE
    y[tng] += shape.tongue_m[0]
    z[tng] += shape.tongue_m[1]
    return np.stack([x, y, z], 1)
