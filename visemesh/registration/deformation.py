"""The non-rigid ICP's deformation models: one sparse least-squares solve per iteration.

`FIT_METHODS` names them for `Params.method`:
* "membrane": one displacement per vertex, stiffness on the change of each edge vector (an
  n x n system shared by x, y and z);
* "Amberg 2007": one affine 3x4 transform per vertex, stiffness on the difference of
  neighbours' transforms (Amberg, Romdhani & Vetter 2007; a 4n x 4n system).
Each is built from the start shape, its edges and their weights, and `solve(alpha, diag_w,
rhs_w)` returns the positions (n, 3) minimising stiffness alpha^2 plus the weighted data terms.
"""

from __future__ import annotations

import numpy as np

from visemesh.formats import Points


class _Membrane:
    """x = unknown positions (n, 3); stiffness on edge-vector change from the start shape."""

    def __init__(self, start: Points, edges: np.ndarray, edge_w: np.ndarray):
        import scipy.sparse as sp

        n, r = len(start), len(edges)
        m = sp.csr_matrix(
            (np.tile([1.0, -1.0], r), (np.repeat(np.arange(r), 2), edges.ravel())), (r, n)
        )
        self.start = start
        self.lap = (m.T @ sp.diags(edge_w) @ m).tocsc()

    def solve(self, alpha: float, diag_w: np.ndarray, rhs_w: np.ndarray) -> Points:
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        lap = (alpha**2) * self.lap
        a = lap + sp.diags(diag_w)
        lu = spla.splu(a.tocsc(), permc_spec="COLAMD")
        return lu.solve(lap @ self.start + rhs_w)


class _Affine:
    """Amberg 2007: one 3x4 affine per vertex, stiffness ||(M (x) G) X||^2, gamma = 1."""

    def __init__(self, start: Points, edges: np.ndarray, edge_w: np.ndarray):
        import scipy.sparse as sp

        n, r = len(start), len(edges)
        m = sp.csr_matrix(
            (np.tile([1.0, -1.0], r), (np.repeat(np.arange(r), 2), edges.ravel())), (r, n)
        )
        mg = sp.kron(sp.diags(np.sqrt(edge_w)) @ m, sp.eye(4)).tocsr()
        self.k = (mg.T @ mg).tocsc()
        self.vh = np.hstack([start, np.ones((n, 1))])
        self.n = n

    def solve(self, alpha: float, diag_w: np.ndarray, rhs_w: np.ndarray) -> Points:
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        n, vh = self.n, self.vh
        k = (alpha**2) * self.k
        blocks = diag_w[:, None, None] * vh[:, :, None] * vh[:, None, :]
        rows = np.repeat(np.arange(4 * n).reshape(n, 4), 4, axis=1).ravel()
        cols = np.tile(np.arange(4 * n).reshape(n, 4), (1, 4)).ravel()
        b = sp.csc_matrix((blocks.ravel(), (rows, cols)), (4 * n, 4 * n))
        a = k + b + sp.eye(4 * n) * 1e-9
        rhs = (vh[:, :, None] * rhs_w[:, None, :]).reshape(4 * n, 3)
        x = spla.splu(a.tocsc(), permc_spec="COLAMD").solve(rhs).reshape(n, 4, 3)
        return np.einsum("ij,ijk->ik", vh, x)


FIT_METHODS = {"Amberg 2007": _Affine, "membrane": _Membrane}
