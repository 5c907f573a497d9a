"""Scan cleanup: drop outliers, thin the cloud, estimate normals that face the scanner.

Inputs:  raw_scan    PLY point cloud, metres, scanner frame (capture[v])
         scanner     scanner.json: {"position_m": [x, y, z], ...} (capture[v])
Outputs: clean_scan  PLY point cloud, float32, with unit normals pointing toward the scanner
         scanner     scanner.json: {"position_m": [x, y, z]} where the clean scan is seen from:
                     the capture's position, or the one found in front of the face for a scan
                     from every side (then with `view`: the nose tip found, how far it stood
                     out, the points seen)
         report      cleanup.json: points in, removed as outliers (by each test), removed by
                     thinning, kept; the spacing and the parameters used; `view` for a scan
                     from every side

Method (visemesh/geometry/cloud.py)
------
Outliers are the union of two tests: a statistical k-nearest-neighbour test (a point whose mean
distance to its k neighbours exceeds the cloud's mean by `std_ratio` standard deviations; this
catches the isolated flecks a range finder throws) and MeshLab's local outlier probability
(`compute_selection_point_cloud_outliers`, Kriegel et al. 2009 LoOP), which alone misses many
isolated points but catches small dense clumps. Thinning keeps one scan point per cell of a
grid `spacing_m` on a side, the one nearest the cell's centre (clustered sampling, in numpy:
`thin` says why not MeshLab's). With spacing_m 0 a scan keeps every inlier up to
`max_points`; a denser one (structured-light scanners give 0.3-1M points) is thinned first, at
the spacing that leaves about max_points, so that cleanup and fit cost what a scan that size
costs, with the lip landmarks about as close. Before it is thinned, the points in cells that
hold a tenth or less of what a typical point's cell holds go (`in_sparse_cells`): stray
points, each with a cell to itself, which thinning would otherwise keep one for one. Normals
are MeshLab's PCA normals (`compute_normal_for_point_clouds`) oriented toward the scanner
position (`viewpos`), then made consistent with it in numpy so the sign never depends on the
library's heuristics.

A scan from every side (a turntable's, or one exported about its own centre, so that the
scanner position lies inside it: `visemesh.geometry.views.surrounding`) is first seen from the
front of the face: the position is found where the nose stands out most
(`visemesh.registration.face_region.seen_from_the_face`), and only the points a scanner there
would see are kept, so that the rest of the chain meets it as a one-view scan.
"""

from __future__ import annotations

from pipeline import Stage, StageContext
from visemesh.formats import read_ply, write_json, write_ply
from visemesh.geometry.cloud import Params, clean
from visemesh.geometry.scans import scanner_position
from visemesh.geometry.views import surrounding
from visemesh.registration.face_region import seen_from_the_face

VERSION = 4  # bump when the same inputs and params would give other bytes


def run(ctx: StageContext, params: Params) -> None:
    points = read_ply(ctx.input("raw_scan")).points
    view = scanner_position(ctx.input("scanner"))
    found = None
    if surrounding(points, view):
        seen, view, found = seen_from_the_face(points)
        points = points[seen]
        ctx.log.info(
            "a scan from every side: seen from %s, in front of the nose found, %d of its points",
            found["position_m"],
            found["points_seen"],
        )
    kept, normals, report = clean(points, view, params, name=str(ctx.input("raw_scan").name))
    seen_from = {"position_m": [float(c) for c in view]}
    if found is not None:
        report["view"] = seen_from["view"] = found
    write_ply(ctx.output("clean_scan"), kept, normals=normals)
    write_json(ctx.output("scanner"), seen_from)
    write_json(ctx.output("report"), report)
    ctx.log.info("kept %d of %d points", report["kept"], report["points_in"])


STAGE = Stage(
    name="cleanup",
    version=VERSION,
    params=Params,
    over="visemes",
    run=run,
    inputs={"raw_scan": "capture.raw_scan", "scanner": "capture.scanner"},
    outputs={"clean_scan": "clean_scan.ply", "scanner": "scanner.json", "report": "cleanup.json"},
    tools=("pymeshlab",),
)
