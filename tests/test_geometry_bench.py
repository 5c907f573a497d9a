"""bench/geometry.py runs: one demo viseme fitted and measured against the studio's truth (the
bench is how the fit's figures are kept; a call to the fit it had not followed had stopped it
with a TypeError, unseen)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.paths import ROOT


@pytest.mark.slow
def test_the_geometry_bench_fits_a_demo_viseme():
    done = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "geometry.py"), "--visemes", "sil"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    # its figures (and its time) are what it reports, not what this test judges
    rows = [line for line in done.stdout.splitlines() if line.startswith("sil ")]
    assert len(rows) == 1 and "face mean" in rows[0] and "lip lm" in rows[0]
