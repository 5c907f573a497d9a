"""plots: the stages' matplotlib calls from threads that start together in a fresh process."""

from __future__ import annotations

import subprocess
import sys

from tests.paths import ROOT

# Three stages' matplotlib users at once, as the threaded scheduler runs fit[v], interior and
# timeline side by side; before stages/plots.py one of them got a half-imported matplotlib.
RACE = """
import sys, threading
from pathlib import Path
import numpy as np
from visemesh.registration import mouth_view, report; from visemesh.speech import timeline
out, start, errors = Path(sys.argv[1]), threading.Barrier(3), []
v = np.random.default_rng(0).random((30, 3)); f = np.array([[0, 1, 2], [2, 3, 4]])
loop = np.array([[x, y, 0.0] for x, y in ((-1, 0), (0, 1), (1, 0), (0, -1))])
jobs = [lambda: report.error_png(out / "e.png", v, f, np.ones(30), "e"),
        lambda: mouth_view.mouth_interior_points(v, loop, np.array([0.0, 0, 1]), np.array([0.0, 1, 0])),
        lambda: timeline.plot(out / "t.png", np.ones((20, 2)) / 2, 25.0, ["a", "b"], None)]
def run(job):
    start.wait()
    try:
        job()
    except Exception as error:
        errors.append(repr(error))
threads = [threading.Thread(target=run, args=(job,)) for job in jobs]
[t.start() for t in threads]; [t.join() for t in threads]
print(errors)
"""


def test_matplotlib_from_threads_at_once(tmp_path):
    for _ in range(4):  # the race needs the first import to overlap; each try a new process
        done = subprocess.run(
            [sys.executable, "-c", RACE, str(tmp_path)],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=120,
        )
        assert done.returncode == 0, done.stderr[-2000:]
        assert done.stdout.strip() == "[]", done.stdout
