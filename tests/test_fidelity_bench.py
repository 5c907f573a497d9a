"""bench/fidelity.py's SSIM: windows that stay inside the compared region."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parents[1] / "bench"


def fidelity():
    sys.path.insert(0, str(BENCH))  # fidelity imports its sibling texture.py
    try:
        spec = importlib.util.spec_from_file_location("fidelity_bench", BENCH / "fidelity.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    finally:
        sys.path.remove(str(BENCH))


def test_ssim_over_a_mask_ignores_what_lies_outside_it():
    """Two faces alike inside the mask, one with nothing around it (our mesh ends at the face)
    and one with a textured scalp around it: windows kept in the mask score them alike (1.0);
    whole-image windows do not, at the mask's outline. A difference inside the mask still
    counts either way."""
    f = fidelity()
    rng = np.random.default_rng(3)
    face = (120 + 40 * rng.random((64, 64, 3))).astype(np.uint8)
    mask = np.zeros((64, 64), bool)
    mask[16:48, 16:48] = True
    ours = np.where(mask[..., None], face, 0).astype(np.uint8)
    truth = np.where(mask[..., None], face, (60 + 120 * rng.random((64, 64, 3)))).astype(np.uint8)
    assert f.ssim(ours, truth, mask) > 0.9999
    assert f.ssim(ours, truth, mask, windows_in_mask=False) < 0.9
    flat = ours.copy()
    flat[20:44, 20:44] = 140  # the face's texture lost inside the mask
    assert f.ssim(flat, truth, mask) < 0.8
