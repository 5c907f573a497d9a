"""matplotlib for the stages: figures and polygon tests, safe to reach from several threads.

The threaded scheduler runs stages side by side, and matplotlib imported for the first time by
two threads at once comes out half-initialised in one of them ("partially initialized module
'matplotlib' has no attribute 'rcParams'": fit[sil] failed that way while timeline plotted).
So every stage reaches matplotlib through here: the first import happens under one lock, and
figures are `matplotlib.figure.Figure` objects of their own rather than pyplot's shared state.
It is imported on first use, not with the stage modules: `import matplotlib.figure` takes
0.6-1 s on the 2-core development machine, which most commands never need.
"""

from __future__ import annotations

import importlib
import threading
from pathlib import Path

import numpy as np

_IMPORT_LOCK = threading.Lock()


def _matplotlib(module: str):
    with _IMPORT_LOCK:
        return importlib.import_module(module)


def inside_polygon(polygon: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(n,) bool: which of points (n, 2) lie inside the closed polygon (k, 2)."""
    return _matplotlib("matplotlib.path").Path(polygon).contains_points(points)


def figure(width_in: float, height_in: float, dpi: int = 100):
    """A new matplotlib Figure of that size, drawn with Agg, shared with no other thread."""
    return _matplotlib("matplotlib.figure").Figure(figsize=(width_in, height_in), dpi=dpi)


def save_png(fig, path: Path) -> None:
    """Write fig as a PNG whose bytes depend on its content alone (no software tag)."""
    _matplotlib("matplotlib.backends.backend_agg").FigureCanvasAgg(fig)
    fig.savefig(path, format="png", metadata={"Software": None})
