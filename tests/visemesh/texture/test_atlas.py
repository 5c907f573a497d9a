"""The atlas's parts per face and texel."""

from __future__ import annotations

import numpy as np

from visemesh.texture.atlas import face_parts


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
    got = face_parts(faces, part)
    assert np.all(got[ring] == SKIN)
    assert np.all(got[deep] == CAVITY)
    others = ~ring
    assert np.array_equal(got[others], codes[others].max(axis=1))
