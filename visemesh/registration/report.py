"""How well a fit matches its scan: distances, collapsed triangles, the error map."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from visemesh.formats import Faces, Points
from visemesh.geometry.mesh import boundary_vertices, closest_points_on_mesh, vertex_normals
from visemesh.rendering.plots import figure, save_png


def fit_errors(
    scan: Points,
    vertices: Points,
    faces: Faces,
    lip_vertices: np.ndarray,
    interior: np.ndarray | None = None,
    interior_surface: tuple[Points, Faces] | None = None,
) -> tuple[dict, np.ndarray]:
    """Scan-to-surface distances in mm over the face and over the lips (scan points whose
    closest mesh point is nearest to a lip-region vertex).

    interior (N,) bool marks the scan points seen through the mouth opening (teeth, tongue,
    cavity: `mouth_interior_points`): the skin does not model them, so they are measured apart,
    against `interior_surface` (vertices, faces) of the placed interior parts when given.

    Left out, and counted: points beyond 10 mm (hair, neck, the mouth's inside), and points
    beyond the template's rim: their closest mesh point lies on the mesh border (the outline or
    the lip opening) and they are off to the side of it rather than in front of or behind the
    surface (offset more than 45 degrees from the normal). Those measure where the template
    ends, not how well it fits. Returns (errors dict, distance (N,) metres)."""
    from scipy.spatial import cKDTree

    d, closest = closest_points_on_mesh(scan, vertices, faces)
    _, near_v = cKDTree(vertices).query(closest)
    rim = boundary_vertices(faces, len(vertices))
    vn = vertex_normals(vertices, faces)
    off = scan - closest
    along = np.abs((off * vn[near_v]).sum(1))
    beyond = rim[near_v] & (along < np.cos(np.radians(45.0)) * d) & (d > 2e-4)
    inside = np.zeros(len(scan), bool) if interior is None else np.asarray(interior, bool)
    covered = (d < 0.010) & ~beyond & ~inside
    lips = covered & lip_vertices[near_v]

    def stats(x):
        x = x * 1e3
        return (
            {
                "mean_mm": round(float(x.mean()), 4),
                "p95_mm": round(float(np.percentile(x, 95)), 4),
                "max_mm": round(float(x.max()), 4),
                "points": int(len(x)),
            }
            if len(x)
            else None
        )

    out = {
        "face": stats(d[covered]),
        "lips": stats(d[lips]),
        "uncovered_points": int((d >= 0.010).sum()),
        "beyond_rim_points": int((beyond & (d < 0.010) & ~inside).sum()),
        "mouth_interior_points": int(inside.sum()),
    }
    if interior_surface is not None and inside.any() and len(interior_surface[1]):
        di, _ = closest_points_on_mesh(scan[inside], *interior_surface)
        out["mouth_interior"] = stats(di)
    return out, d


def collapsed_fraction(start: Points, fitted: Points, faces: Faces) -> float:
    def area(v):
        return np.linalg.norm(
            np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]]), axis=1
        )

    return float(np.mean(area(fitted) < 0.1 * area(start)))


def error_png(
    path: Path, vertices: Points, faces: Faces, vertex_error_mm: np.ndarray, title: str
) -> None:
    """Front view of the mesh coloured by error (mm), deterministic bytes (no metadata)."""
    fig = figure(4, 4.6)
    ax = fig.subplots()
    tpc = ax.tripcolor(
        vertices[:, 0] * 1e3,
        vertices[:, 1] * 1e3,
        faces,
        np.clip(vertex_error_mm, 0, 3),
        shading="gouraud",
        cmap="magma",
        vmin=0,
        vmax=3,
    )
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("x mm")
    fig.colorbar(tpc, ax=ax, label="scan distance, mm (clipped at 3)")
    save_png(fig, path)


def landmark_sources(
    fitted: Points,
    given: dict[int, np.ndarray],
    found: dict[str, list[float]],
    photo: dict[int, np.ndarray] | None = None,
    contrast: dict[int, float] | None = None,
) -> tuple[dict, dict]:
    """Where each of the fit's 68 landmarks came from and how far the fit ended from it.

    fitted (68, 3) the fitted mesh's landmark vertices (NaN rows: a landmark the template
    lacks); given {ibug index: (3,)} the session's landmarks; found {"ibug_<i>": (3,)} those
    the scan's profiles gave (`lip_features`); photo {ibug index: (3,)} those the viseme's
    photo gave (`photo_lips`), with their edge `contrast` (how sure). Returns ({index:
    {"source", "off_mm"[, "contrast"]}}, counts by source): "given", "photo" and "scan profile"
    with how far the fitted landmark lies from where that source put it, "template" (no
    source: where the template's proportions put it, not measured on the scan) with none.
    """
    photo, contrast = photo or {}, contrast or {}
    sources, counts = {}, {"given": 0, "photo": 0, "scan profile": 0, "template": 0}
    for i, position in enumerate(np.asarray(fitted, np.float64)):
        if not np.all(np.isfinite(position)):
            continue
        target = given.get(i)
        source = "given"
        if target is None and i in photo:
            target, source = photo[i], "photo"
        if target is None and f"ibug_{i}" in found:
            target, source = found[f"ibug_{i}"], "scan profile"
        if target is None:
            source = "template"
        off = None if target is None else np.linalg.norm(position - np.asarray(target)) * 1e3
        sources[str(i)] = {"source": source, "off_mm": None if off is None else round(off, 3)}
        if source == "photo":
            sources[str(i)]["contrast"] = contrast.get(i)
        counts[source] += 1
    return sources, counts
