"""Scan cleanup: drop outliers, thin the cloud, estimate normals that face the scanner.

Inputs:  raw_scan    PLY point cloud, metres, scanner frame (capture[v])
         scanner     scanner.json: {"position_m": [x, y, z], ...} (capture[v])
Outputs: clean_scan  PLY point cloud, float32, with unit normals pointing toward the scanner
         report      cleanup.json: points in, removed as outliers (by each test), removed by
                     thinning, kept; the spacing and the parameters used

Method
------
Outliers are the union of two tests: a statistical k-nearest-neighbour test (a point whose mean
distance to its k neighbours exceeds the cloud's mean by `std_ratio` standard deviations; this
catches the isolated flecks a range finder throws) and MeshLab's local outlier probability
(`compute_selection_point_cloud_outliers`, Kriegel et al. 2009 LoOP), which alone misses many
isolated points but catches small dense clumps. Thinning keeps at most one point per
`spacing_m` (MeshLab's Poisson-disk `generate_simplified_point_cloud`), skipped when 0. Normals
are MeshLab's PCA normals (`compute_normal_for_point_clouds`) oriented toward the scanner
position (`viewpos`), then made consistent with it in numpy so the sign never depends on the
library's heuristics.
"""
from __future__ import annotations

import functools
import json
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from pipeline import InputError, Stage, StageContext

from .formats import Points, read_ply, write_json, write_ply
from .scan_import import orient_normals

T = TypeVar("T")

VERSION = 1


@dataclass(frozen=True)
class Params:
    neighbours: int = 16
    std_ratio: float = 2.5
    loop_probability: float = 0.95      # MeshLab outlier probability threshold
    loop_neighbours: int = 24
    spacing_m: float = 0.0              # thinning; 0 keeps every inlier
    normal_neighbours: int = 12
    min_points: int = 1000


def check_scan(points: Points, name: str, min_points: int) -> None:
    """InputError for scans that cannot be a face in metres."""
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{name}: points must be (n, 3), got {points.shape}")
    if len(points) < min_points:
        raise InputError(f"{name}: {len(points)} points, at least {min_points} needed; rescan "
                         f"or check the export")
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        raise InputError(f"{name}: {int((~finite).sum())} points are NaN or infinite; "
                         f"re-export the scan without invalid samples")
    span = np.percentile(points, 95, axis=0) - np.percentile(points, 5, axis=0)
    if span.max() > 2.0:
        raise InputError(f"{name}: the scan spans {span.max():.1f} units; a face in metres spans "
                         f"about 0.2 (is it in millimetres? multiply by 0.001)")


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


@on_meshlab_thread
def thin(points: Points, spacing_m: float) -> np.ndarray:
    """Indices (sorted) of a Poisson-disk subset with at least `spacing_m` between points."""
    from scipy.spatial import cKDTree
    if spacing_m <= 0:
        return np.arange(len(points))
    import pymeshlab
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.ascontiguousarray(points, np.float64)))
    ms.generate_simplified_point_cloud(samplenum=len(points),
                                       radius=pymeshlab.PureValue(spacing_m))
    kept = ms.current_mesh().vertex_matrix()
    _, idx = cKDTree(points).query(kept)
    return np.unique(idx)


@on_meshlab_thread
def oriented_normals(points: Points, viewpoint_m: np.ndarray, neighbours: int) -> np.ndarray:
    """(n, 3) float32 unit normals, each with a positive component toward the viewpoint."""
    import pymeshlab
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.ascontiguousarray(points, np.float64)))
    ms.compute_normal_for_point_clouds(k=neighbours, smoothiter=0, flipflag=True,
                                       viewpos=np.asarray(viewpoint_m, np.float64))
    n = np.asarray(ms.current_mesh().vertex_normal_matrix(), np.float64)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    return orient_normals(points, n, viewpoint_m).astype(np.float32)


def clean(points: Points, viewpoint_m: np.ndarray, params: Params, name: str = "raw_scan"):
    """The whole cleanup on arrays. Returns (points (k, 3), normals (k, 3), report dict)."""
    points = np.asarray(points, np.float64)
    check_scan(points, name, params.min_points)
    stat = statistical_outliers(points, params.neighbours, params.std_ratio)
    loop = loop_outliers(points, params.loop_probability, params.loop_neighbours)
    bad = stat | loop
    inliers = points[~bad]
    if len(inliers) < params.min_points:
        raise InputError(f"{name}: only {len(inliers)} of {len(points)} points survive outlier "
                         f"removal; check the scan or raise cleanup.std_ratio")
    keep = thin(inliers, params.spacing_m)
    kept = inliers[keep]
    normals = oriented_normals(kept, viewpoint_m, params.normal_neighbours)
    report = {"points_in": int(len(points)), "outliers_statistical": int(stat.sum()),
              "outliers_loop": int(loop.sum()), "outliers_removed": int(bad.sum()),
              "thinned_away": int(len(inliers) - len(kept)), "kept": int(len(kept)),
              "viewpoint_m": [float(v) for v in viewpoint_m]}
    return kept, normals, report


def scanner_position(path: Path | None) -> np.ndarray:
    if path is None:
        return np.zeros(3)
    try:
        pos = json.loads(Path(path).read_text(encoding="utf-8"))["position_m"]
        pos = np.asarray(pos, np.float64).reshape(3)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: no valid position_m ({exc}); expected "
                         f'{{"position_m": [x, y, z], ...}}') from None
    return pos


def run(ctx: StageContext, params: Params) -> None:
    cloud = read_ply(ctx.input("raw_scan"))
    view = scanner_position(ctx.input("scanner"))
    kept, normals, report = clean(cloud.points, view, params, name=str(ctx.input("raw_scan").name))
    write_ply(ctx.output("clean_scan"), kept, normals=normals)
    write_json(ctx.output("report"), report)
    ctx.log.info("kept %d of %d points", report["kept"], report["points_in"])


STAGE = Stage(name="cleanup", version=VERSION, params=Params, over="visemes", run=run,
              inputs={"raw_scan": "capture.raw_scan", "scanner": "capture.scanner"},
              outputs={"clean_scan": "clean_scan.ply", "report": "cleanup.json"},
              tools=("pymeshlab",))
