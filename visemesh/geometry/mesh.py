"""Triangle-mesh utilities: normals, edges and borders, closest points, similarity fits.

Arrays in metres unless said: vertices (n, 3) float64, faces (m, 3) int.
"""

from __future__ import annotations

import numpy as np

from visemesh.formats import Faces, Points


def umeyama(
    src: Points, dst: Points, with_scale: bool = True, weights: np.ndarray | None = None
) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity dst ~ s R src + t (Umeyama 1991).

    src, dst : (k, 3) float64, corresponding points.  Returns (s, R (3, 3), t (3,)).
    """
    w = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    a, b = src - mu_s, dst - mu_d
    cov = (b * w[:, None]).T @ a
    u, sig, vt = np.linalg.svd(cov)
    d = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2, 2] = -1.0
    rot = u @ d @ vt
    var = (w * (a**2).sum(1)).sum()
    s = float(np.trace(np.diag(sig) @ d) / var) if with_scale else 1.0
    return s, rot, mu_d - s * rot @ mu_s


def vertex_normals(vertices: Points, faces: Faces) -> np.ndarray:
    """Area-weighted unit vertex normals, (n, 3) float64."""
    fn = np.cross(
        vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]
    )
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-20)


def edges_of(faces: Faces) -> np.ndarray:
    """Unique undirected edges (r, 2) int64, sorted."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    return np.unique(e.astype(np.int64), axis=0)


def boundary_vertices(faces: Faces, n: int) -> np.ndarray:
    """(n,) bool: vertices on an edge used by exactly one face."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    u, c = np.unique(e, axis=0, return_counts=True)
    out = np.zeros(n, bool)
    out[u[c == 1].ravel()] = True
    return out


def closest_points_on_mesh(
    points: Points, vertices: Points, faces: Faces, candidates: int = 12
) -> tuple[np.ndarray, np.ndarray]:
    """Closest point of a triangle mesh to each query point.

    points : (q, 3), vertices (n, 3), faces (m, 3). Triangles are searched among the
    `candidates` whose centroids are nearest (exact for meshes whose triangles are small
    compared with the query distances, which holds for fitted faces and their scans).
    Returns (distance (q,) float64, closest (q, 3) float64), metres in, metres out.
    """
    return mesh_query(vertices, faces, candidates)(points)


def mesh_query(vertices: Points, faces: Faces, candidates: int = 12):
    """`closest_points_on_mesh` for one mesh queried many times: its triangles and their
    centroids' k-d tree are built once. Returns a function points -> (distance, closest)."""
    from scipy.spatial import cKDTree

    tri = vertices[faces]
    tree = cKDTree(tri.mean(axis=1))
    k = min(candidates, len(faces))

    def query(points: Points) -> tuple[np.ndarray, np.ndarray]:
        _, cand = tree.query(points, k=k)
        cand = cand.reshape(len(points), k)
        best_d = np.full(len(points), np.inf)
        best_p = np.zeros_like(points)
        for j in range(k):
            t = tri[cand[:, j]]
            p = _closest_on_triangles(points, t[:, 0], t[:, 1], t[:, 2])
            d = np.linalg.norm(points - p, axis=1)
            better = d < best_d
            best_d[better], best_p[better] = d[better], p[better]
        return best_d, best_p

    return query


def _closest_on_triangles(p, a, b, c):
    """Vectorised closest point on triangles abc to points p (Ericson, Real-Time Collision
    Detection, 5.1.5), all (q, 3)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - b
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - c
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    denom = np.where(np.abs(denom) < 1e-30, 1e-30, denom)
    v = vb / denom
    w = vc / denom
    out = a + ab * v[:, None] + ac * w[:, None]  # interior
    # edges and vertices, in reverse priority so the right region wins
    with np.errstate(divide="ignore", invalid="ignore"):
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        out[m] = (b + (c - b) * t_bc[:, None])[m]
        t_ac = d2 / (d2 - d6)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out[m] = (a + ac * t_ac[:, None])[m]
        t_ab = d1 / (d1 - d3)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out[m] = (a + ab * t_ab[:, None])[m]
    m = (d6 >= 0) & (d5 <= d6)
    out[m] = c[m]
    m = (d3 >= 0) & (d4 <= d3)
    out[m] = b[m]
    m = (d1 <= 0) & (d2 <= 0)
    out[m] = a[m]
    return out
