"""What the range finder sees of the subject: its pixel grid and the range image it measures.

`ScannerGrid` is the range finder's pinhole grid (at the origin, looking down -z);
`range_image` rasterises the subject's mesh of a viseme on it and adds what a real device
gives: Gaussian depth noise, outliers (flying pixels), small holes and no return at grazing
angles. The emulated device (studio/emulator.py) serves these images.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from studio.raster import rasterise
from studio.subject import mesh


@dataclass(frozen=True)
class ScannerGrid:
    """The range finder's own pinhole grid: pixel (col, row) looks along
    ((col - cx) / fx, -(row - cy) / fy, -1) from the origin; depth is along -z, metres."""

    width: int = 256
    height: int = 304
    fx: float = 500.0
    fy: float = 500.0

    @property
    def cx(self) -> float:
        return (self.width - 1) / 2

    @property
    def cy(self) -> float:
        return (self.height - 1) / 2


def range_image(
    viseme: str,
    grid: ScannerGrid = ScannerGrid(),
    noise_m: float = 0.0002,
    outlier_fraction: float = 0.01,
    holes: int = 6,
    seed: int = 0,
) -> np.ndarray:
    """Depth (height, width) float64 in metres along -z as the range finder measures it; 0 = no
    return. Gaussian depth noise, ~1 % outliers (flying pixels), small holes and no return at
    grazing angles. Deterministic for a viseme and seed."""
    g = mesh(viseme)
    v = g.vertices
    d = -v[:, 2]
    pix = np.stack([grid.cx + grid.fx * v[:, 0] / d, grid.cy - grid.fy * v[:, 1] / d], 1)
    r = rasterise(pix, d, g.faces, grid.width, grid.height)
    covered = r.face >= 0
    depth = np.zeros((grid.height, grid.width))
    pts = r.interpolate(g.faces, v)
    depth[covered] = -pts[covered, 2]
    # No return where the surface is seen edge-on (|cos| < 0.12).
    tri = g.vertices[g.faces[r.face[covered]]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-30
    view = pts[covered] / np.linalg.norm(pts[covered], axis=1, keepdims=True)
    grazing = np.abs(np.einsum("ij,ij->i", n, view)) < 0.12
    vals = depth[covered]
    vals[grazing] = 0.0
    depth[covered] = vals
    rng = np.random.default_rng([seed, zlib.crc32(viseme.encode())])
    valid = depth > 0
    depth[valid] += rng.normal(0.0, noise_m, int(valid.sum()))
    rows, cols = np.nonzero(valid)
    n_out = int(round(outlier_fraction * len(rows)))
    pick = rng.choice(len(rows), n_out, replace=False)
    depth[rows[pick], cols[pick]] += rng.choice([-1, 1], n_out) * rng.uniform(0.004, 0.04, n_out)
    yy, xx = np.mgrid[0 : grid.height, 0 : grid.width]
    for _ in range(holes):
        k = rng.integers(len(rows))
        radius = rng.uniform(1.0, 3.0)
        depth[(yy - rows[k]) ** 2 + (xx - cols[k]) ** 2 <= radius**2] = 0.0
    return depth


def scan_points(viseme: str, grid: ScannerGrid = ScannerGrid(), seed: int = 0) -> np.ndarray:
    """(n, 3) float64 metres, scanner frame: the range image's points as the device gives them."""
    depth = range_image(viseme, grid, seed=seed)
    rows, cols = np.nonzero(depth)
    d = depth[rows, cols]
    return np.stack([(cols - grid.cx) / grid.fx * d, -(rows - grid.cy) / grid.fy * d, -d], axis=1)
