"""Samples of a point cloud chosen by where the points lie, not by their order in the array:
the same scan shuffled, or with its last digits jittered, gives the same sample.

Our own: numpy's and MeshLab's samplers draw by index.
"""

from __future__ import annotations

import numpy as np

from visemesh.formats import Points

# `position_sample`'s grid in metres: scan points a millimetre apart rarely share a cell, and a
# jitter of 1e-9 m (a scanner's last digit) carries about one point in 400,000 into another.
SAMPLE_QUANTUM_M = 1e-3


def position_sample(points: Points, count: int, quantum: float) -> np.ndarray:
    """Indices (sorted) of `count` of `points` (all of them if fewer), drawn as a seeded random
    draw would be but chosen by where each point lies, not by its place in the array: each
    point's rank is a hash of its cell in a grid `quantum` on a side (the points' units) and of
    its place among that cell's points by their coordinates. A shuffled scan keeps the same
    points; a jitter far below `quantum` changes a rank only for the rare point it carries
    across a cell's wall."""
    if len(points) <= count:
        return np.arange(len(points))
    points = np.asarray(points, np.float64)
    cell = np.floor(points / quantum).astype(np.int64)
    by_cell = np.lexsort((points[:, 2], points[:, 1], points[:, 0], *cell.T[::-1]))
    sorted_cells = cell[by_cell]
    starts = np.r_[True, np.any(sorted_cells[1:] != sorted_cells[:-1], axis=1)]
    first_of_cell = np.maximum.accumulate(np.where(starts, np.arange(len(points)), 0))
    place = np.empty(len(points), np.int64)
    place[by_cell] = np.arange(len(points)) - first_of_cell
    rank = np.zeros(len(points), np.uint64)
    with np.errstate(over="ignore"):
        for key in (*cell.T, place):
            rank = _mix64(rank ^ _mix64(key.view(np.uint64)))
    order = np.lexsort((points[:, 2], points[:, 1], points[:, 0], rank))
    return np.sort(order[:count])


def _mix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser (Steele et al. 2014): every input bit reaches every output bit."""
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))
