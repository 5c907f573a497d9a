"""The UV atlas: one texture layout (xatlas) for every viseme, and meshes split at its seams.

xatlas (Young's port of thekla_atlas: segment into charts, LSCM/ABF parameterisation, pack) runs
on a Taubin-smoothed copy of the mesh (Taubin 1995, lambda/mu smoothing, which does not shrink):
the fit's sub-millimetre creases and scan noise otherwise make xatlas's normal-deviation cost
split the face into hundreds of tiny charts that bake and filter badly. UVs are (k, 2) float32 in
[0, 1], v up (OpenGL); vertex_of_uv (k,) is the mesh vertex of each UV vertex.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from visemesh.params_check import check_params


@dataclass(frozen=True)
class Params:
    padding_px_per_512: float = 2.0  # padding = max(1, round(this * texture_px / 512))
    smoothing_iterations: int = 10  # Taubin lambda/mu passes on the layout's copy of the mesh
    max_chart_area: float = 0.0  # xatlas ChartOptions.max_chart_area (0 = no limit)
    max_iterations: int = 1  # ChartOptions.max_iterations
    max_cost: float = 8.0  # ChartOptions.max_cost (xatlas default 2): larger charts
    normal_deviation_weight: float = 0.25  # ChartOptions (xatlas default 2)
    # ChartOptions (xatlas default 6): evaluating it took half the layout's time or more for
    # charts no fewer (over the demo's 15 fits 31-321 charts with it, 33-190 without)
    straightness_weight: float = 0.0

    def __post_init__(self) -> None:
        # xatlas takes the iteration count as unsigned: a negative one is a TypeError there
        check_params(
            self,
            counts=("max_iterations",),
            non_negative=(
                "padding_px_per_512",
                "smoothing_iterations",
                "max_chart_area",
                "max_cost",
                "normal_deviation_weight",
                "straightness_weight",
            ),
        )


def taubin_smooth(
    vertices: np.ndarray, faces: np.ndarray, iterations: int, lam: float = 0.5, mu: float = -0.53
) -> np.ndarray:
    """Taubin (1995) lambda/mu smoothing with uniform weights: (n, 3) -> (n, 3) float64."""
    import scipy.sparse as sp

    x = np.asarray(vertices, np.float64).copy()
    if iterations <= 0:
        return x
    n = len(x)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    e = np.unique(np.sort(e, axis=1), axis=0)
    e = np.concatenate([e, e[:, ::-1]])
    adj = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), (n, n))
    avg = sp.diags(1.0 / np.maximum(np.asarray(adj.sum(axis=1)).ravel(), 1.0)) @ adj
    for _ in range(iterations):
        x = x + lam * (avg @ x - x)
        x = x + mu * (avg @ x - x)
    return x


def build_atlas(
    vertices: np.ndarray,
    faces: np.ndarray,
    texture_px: int,
    padding_px: int,
    params: Params = Params(),
):
    """xatlas on one mesh. vertices (n, 3) metres, faces (m, 3).

    Returns (uv (k, 2) float32 in [0, 1] v up, faces_uv (m, 3) int32, vertex_of_uv (k,) int32,
    info dict).
    """
    import xatlas

    atlas = xatlas.Atlas()
    smooth = taubin_smooth(vertices, faces, params.smoothing_iterations)
    # xatlas's chart-growing costs and epsilons are absolute: in metres a face is so small that
    # it splits into ~400 charts; in decimetres it makes sensible ones.
    atlas.add_mesh(
        np.ascontiguousarray(smooth * 10.0, np.float32), np.ascontiguousarray(faces, np.uint32)
    )
    chart = xatlas.ChartOptions()
    chart.max_iterations = params.max_iterations
    chart.max_chart_area = params.max_chart_area
    chart.max_cost = params.max_cost
    chart.normal_deviation_weight = params.normal_deviation_weight
    chart.straightness_weight = params.straightness_weight
    pack = xatlas.PackOptions()
    pack.resolution = int(texture_px)
    pack.padding = int(padding_px)
    pack.bilinear = True
    pack.blockAlign = False
    pack.bruteForce = False
    atlas.generate(chart, pack)
    vmapping, indices, uvs = atlas[0]
    info = {
        "charts": int(atlas.chart_count),
        "atlas_px": [int(atlas.width), int(atlas.height)],
        "utilization": round(float(np.mean(atlas.utilization)), 4),
        "padding_px": int(padding_px),
        "smoothing_iterations": params.smoothing_iterations,
    }
    return (
        np.asarray(uvs, np.float32),
        np.asarray(indices, np.int32),
        np.asarray(vmapping, np.int32),
        info,
    )


def split_at_seams(vertices: np.ndarray, vertex_of_uv: np.ndarray) -> np.ndarray:
    """(k, 3): the mesh vertex of each UV vertex."""
    return np.asarray(vertices)[np.asarray(vertex_of_uv)]
