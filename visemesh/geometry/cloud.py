"""Point-cloud cleanup: outlier tests, grid thinning and normals that face the scanner.

Outliers are the union of a statistical k-nearest-neighbour test and MeshLab's local outlier
probability (Kriegel et al. 2009 LoOP); thinning keeps one point per grid cell, the one nearest
the cell's centre; normals are MeshLab's PCA normals made consistent with the scanner position.
Every pymeshlab call runs on one thread (`on_meshlab_thread`). Points are (n, 3) metres.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from pipeline import InputError
from visemesh.formats import Points
from visemesh.geometry.scans import orient_normals
from visemesh.params_check import check_params

T = TypeVar("T")


# A dense scan's cell holding under this share of the median cell's points is stray points
# (`in_sparse_cells`); the scan's own edges fill a third of a cell or more.
STRAY_CELL_SHARE = 0.1


@dataclass(frozen=True)
class Params:
    neighbours: int = 16
    std_ratio: float = 2.5
    loop_probability: float = 0.95  # MeshLab outlier probability threshold
    loop_neighbours: int = 24
    spacing_m: float = 0.0  # thinning grid; 0: none below max_points
    max_points: int = 80000  # a denser scan thinned to about this many (0: never)
    normal_neighbours: int = 12
    min_points: int = 1000

    def __post_init__(self) -> None:
        check_params(
            self,
            counts=("neighbours", "loop_neighbours", "normal_neighbours", "min_points"),
            non_negative=("spacing_m", "max_points"),
            positive=("std_ratio",),
            fractions=("loop_probability",),
        )


def check_scan(points: Points, name: str, min_points: int) -> None:
    """InputError for scans that cannot be a face in metres."""
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{name}: points must be (n, 3), got {points.shape}")
    if len(points) < min_points:
        raise InputError(
            f"{name}: {len(points)} points, at least {min_points} needed; rescan "
            f"or check the export"
        )
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        raise InputError(
            f"{name}: {int((~finite).sum())} points are NaN or infinite; "
            f"re-export the scan without invalid samples"
        )
    span = np.percentile(points, 95, axis=0) - np.percentile(points, 5, axis=0)
    if span.max() > 2.0:
        raise InputError(
            f"{name}: the scan spans {span.max():.1f} units; a face in metres spans "
            f"about 0.2 (is it in millimetres? multiply by 0.001)"
        )


def statistical_outliers(points: Points, neighbours: int, std_ratio: float) -> np.ndarray:
    """(n,) bool: points whose mean k-NN distance is unusually large.

    points : (n, 3) float64 metres.
    """
    from scipy.spatial import cKDTree

    d, _ = cKDTree(points).query(points, k=neighbours + 1)
    mean = d[:, 1:].mean(axis=1)
    return mean > mean.mean() + std_ratio * mean.std()


# MeshLab is not safe to drive from several threads: calls from a thread pool abort the process
# now and then (glibc "malloc_consolidate(): unaligned fastbin chunk"), even one call at a time
# under a lock. Every pymeshlab call therefore runs on this one thread, whichever thread asks.
_MESHLAB_THREAD = ThreadPoolExecutor(max_workers=1, thread_name_prefix="meshlab")


def on_meshlab_thread(func: Callable[..., T]) -> Callable[..., T]:
    @functools.wraps(func)
    def call(*args: Any, **kwargs: Any) -> T:
        if threading.current_thread().name.startswith("meshlab"):
            return func(*args, **kwargs)
        return _MESHLAB_THREAD.submit(func, *args, **kwargs).result()

    return call


@on_meshlab_thread
def loop_outliers(points: Points, probability: float, neighbours: int) -> np.ndarray:
    """(n,) bool: MeshLab's local outlier probability above `probability`."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.ascontiguousarray(points, np.float64)))
    ms.compute_selection_point_cloud_outliers(propthreshold=probability, knearest=neighbours)
    return np.asarray(ms.current_mesh().vertex_selection_array(), bool)


def grid_cells(points: Points, spacing_m: float) -> np.ndarray:
    """(n,) int64: which cell of a grid `spacing_m` on a side (from the points' minimum) each
    point falls in."""
    ijk = np.floor((points - points.min(axis=0)) / spacing_m).astype(np.int64)
    dims = ijk.max(axis=0) + 1
    return (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]


def thin(points: Points, spacing_m: float) -> np.ndarray:
    """Indices (sorted) of one point per grid cell `spacing_m` on a side: the one nearest the
    cell's centre (all of them when spacing_m <= 0). A surface crosses some cells near a
    corner, so neighbours can be closer than the spacing (on a sphere a median 0.64 of it).

    Our own, in numpy: MeshLab's Poisson-disk simplification (`generate_simplified_point_cloud`)
    keeps a different subset on every call, and its clustered vertex sampling
    (`generate_sampling_clustered_vertex`, the same rule) left the heap corrupt (the process
    aborted at exit, "malloc_consolidate(): unaligned fastbin chunk") and is slower.
    """
    if spacing_m <= 0:
        return np.arange(len(points))
    cell = grid_cells(points, spacing_m)
    offset = (points - points.min(axis=0)) / spacing_m
    off_centre = np.linalg.norm(offset - np.floor(offset) - 0.5, axis=1)
    order = np.lexsort((np.arange(len(points)), off_centre, cell))  # ties: the first point
    _, first = np.unique(cell[order], return_index=True)
    return np.sort(order[first])


def in_sparse_cells(points: Points, spacing_m: float, share: float) -> np.ndarray:
    """(n,) bool: the points in grid cells (`grid_cells`) holding fewer than `share` of the
    points of the cell a typical point lies in (the median over points, not over cells: a
    1 % sprinkle of strays over a 5M-point scan holds more cells than the surface). On a scan
    dense enough to be thinned, the surface fills its cells with dozens of points and a stray
    point has a cell to itself: thinned first, the strays kept their cells and made up two
    thirds of what the outlier tests saw (the fit then diverged)."""
    _, cell, count = np.unique(
        grid_cells(points, spacing_m), return_inverse=True, return_counts=True
    )
    per_point = count[cell.ravel()]
    return per_point < share * np.median(per_point)


def spacing_for(points: Points, max_points: int) -> float:
    """The grid spacing (metres) that leaves at most, and about, `max_points` of `points` one
    per cell. A surface's occupied cells go as 1 / spacing^2, so a few rescalings converge."""
    spacing = 0.001
    for _ in range(4):
        spacing *= np.sqrt(len(np.unique(grid_cells(points, spacing))) / max_points)
    while len(np.unique(grid_cells(points, spacing))) > max_points:
        spacing *= 1.02
    return float(spacing)


@on_meshlab_thread
def oriented_normals(points: Points, viewpoint_m: np.ndarray, neighbours: int) -> np.ndarray:
    """(n, 3) float32 unit normals, each with a positive component toward the viewpoint."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.ascontiguousarray(points, np.float64)))
    ms.compute_normal_for_point_clouds(
        k=neighbours, smoothiter=0, flipflag=True, viewpos=np.asarray(viewpoint_m, np.float64)
    )
    n = np.asarray(ms.current_mesh().vertex_normal_matrix(), np.float64)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    return orient_normals(points, n, viewpoint_m).astype(np.float32)


def clean(points: Points, viewpoint_m: np.ndarray, params: Params, name: str = "raw_scan"):
    """The whole cleanup on arrays. Returns (points (k, 3), normals (k, 3), report dict)."""
    points = np.asarray(points, np.float64)
    check_scan(points, name, params.min_points)
    n_in, spacing, first, stray = len(points), params.spacing_m, 0, 0
    if spacing <= 0 and 0 < params.max_points < len(points):
        # thinned before the outlier tests, which then cost what a scan of max_points costs
        sparse = in_sparse_cells(points, spacing_for(points, params.max_points), STRAY_CELL_SHARE)
        stray = int(sparse.sum())
        points = points[~sparse]
        spacing = spacing_for(points, params.max_points)  # the surface's own cells, strays gone
        points = points[thin(points, spacing)]
        first = n_in - stray - len(points)
    stat = statistical_outliers(points, params.neighbours, params.std_ratio)
    loop = loop_outliers(points, params.loop_probability, params.loop_neighbours)
    bad = stat | loop
    inliers = points[~bad]
    if len(inliers) < params.min_points:
        raise InputError(
            f"{name}: only {len(inliers)} of {n_in} points survive outlier "
            f"removal; check the scan or raise cleanup.std_ratio"
        )
    kept = inliers if first else inliers[thin(inliers, spacing)]
    normals = oriented_normals(kept, viewpoint_m, params.normal_neighbours)
    report = {
        "points_in": int(n_in),
        "outliers_statistical": int(stat.sum()),
        "outliers_loop": int(loop.sum()),
        "outliers_sparse_cells": stray,
        "outliers_removed": int(bad.sum()) + stray,
        "thinned_away": int(first or len(inliers) - len(kept)),
        "kept": int(len(kept)),
        "spacing_m": round(spacing, 7),
        "viewpoint_m": [float(v) for v in viewpoint_m],
    }
    return kept, normals, report
