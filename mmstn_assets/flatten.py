"""Symmetric conformal Tutte embedding of a face disk onto the unit square.

Arrays: ``vertices (N, 3) float`` mm, centred (mirror plane x = 0), ``faces (M, 3) int``,
``mirror (N,) int``; the result ``uv (N, 2)`` in [0, 1]², u = 0 the subject's right edge,
v = 0 the top (forehead). The midline goes to u = 0.5.

The recipe (DESIGN.md, "The flattening"), readable as libigl's tutorial:
1. ``midline_path``: edge path from the top to the bottom of the boundary closest to x = 0
   (on a topologically symmetric mesh: through the mirror-fixed vertices only);
2. ``split_halves``: cut along it; each half's boundary is the midline plus half the outer loop;
3. ``half_square_boundary``: midline at u = 0.5 by arc length, the half loop round the other
   three sides of the half square by arc length, corners pinned to vertices;
4. ``igl.harmonic``: interior vertices by the cotangent Laplacian; ``igl.flipped_triangles``
   counts fold-overs, and a fold-over triggers the positive mean-value-weight fallback;
5. on a symmetric mesh the right half is solved and reflected through the mirror map,
   otherwise each half is solved with mirrored boundary conditions.
"""

from __future__ import annotations

import dataclasses

import igl
import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

from .errors import AssetError
from .topology import boundary_loops


@dataclasses.dataclass
class Embedding:
    """``uv (N, 2)`` plus what the report needs."""

    uv: np.ndarray
    midline: np.ndarray  # (P,) vertex path top -> bottom
    weights: str  # "cotangent" or "mean-value"
    flipped: int  # flipped triangles of the final embedding
    flipped_cotangent: int  # flipped triangles of the cotangent attempt
    mode: str = ""  # how the left half got its uv (see MODES)


def _edge_graph(faces: np.ndarray, n: int, weight: np.ndarray | None = None) -> sp.csr_matrix:
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    edges = np.unique(edges, axis=0)
    data = np.ones(len(edges)) if weight is None else weight(edges)
    graph = sp.coo_matrix((data, (edges[:, 0], edges[:, 1])), shape=(n, n))
    return (graph + graph.T).tocsr()


def boundary_endpoints(vertices: np.ndarray, outer: np.ndarray, mirror: np.ndarray, symmetric: bool) -> tuple[int, int]:
    """Top and bottom boundary vertices of the midline (mirror-fixed when ``symmetric``)."""
    if symmetric:
        candidates = outer[mirror[outer] == outer]
        if len(candidates) != 2:
            raise AssetError(f"flatten: outer boundary has {len(candidates)} mirror-fixed vertices, expected 2")
    else:
        candidates = outer
    y = vertices[candidates, 1]
    centre_y = vertices[outer, 1].mean()
    score = np.abs(vertices[candidates, 0])
    upper, lower = candidates[y > centre_y], candidates[y <= centre_y]
    if len(upper) == 0 or len(lower) == 0:
        raise AssetError("flatten: cannot find a top and a bottom boundary vertex on the mirror plane")
    top = upper[np.argmin(score[y > centre_y])]
    bottom = lower[np.argmin(score[y <= centre_y])]
    return int(top), int(bottom)


def midline_path(vertices: np.ndarray, faces: np.ndarray, mirror: np.ndarray, symmetric: bool) -> np.ndarray:
    """Vertex path ``(P,)`` from the top to the bottom boundary vertex, closest to x = 0.

    Edge cost: length, plus 100 × the mean |x| of its ends (mm) so that the path hugs the plane;
    on a symmetric mesh only edges between mirror-fixed vertices are allowed. Boundary vertices
    other than the two ends are excluded so that the cut makes exactly two halves.
    """
    n = len(vertices)
    outer = boundary_loops(faces)[0]
    top, bottom = boundary_endpoints(vertices, outer, mirror, symmetric)
    allowed = np.ones(n, dtype=bool)
    allowed[outer] = False
    allowed[[top, bottom]] = True
    if symmetric:
        allowed &= mirror == np.arange(n)

    def cost(edges):
        a, b = edges[:, 0], edges[:, 1]
        length = np.linalg.norm(vertices[a] - vertices[b], axis=1)
        c = length + 100.0 * 0.5 * (np.abs(vertices[a, 0]) + np.abs(vertices[b, 0]))
        return np.where(allowed[a] & allowed[b], c + 1e-9, 0.0)

    graph = _edge_graph(faces, n, cost)
    graph.eliminate_zeros()
    distance, predecessor = csgraph.dijkstra(graph, directed=False, indices=top, return_predecessors=True)
    if not np.isfinite(distance[bottom]):
        raise AssetError("flatten: no midline path from the top to the bottom of the boundary"
                         + (" through mirror-fixed vertices" if symmetric else ""))
    path = [bottom]
    while path[-1] != top:
        path.append(int(predecessor[path[-1]]))
    return np.asarray(path[::-1], dtype=np.int64)


def split_halves(vertices: np.ndarray, faces: np.ndarray, path: np.ndarray) -> np.ndarray:
    """``(M,) bool``: True for faces on the subject's right (x < 0) side of the cut ``path``."""
    m = len(faces)
    cut = {tuple(sorted(e)) for e in zip(path[:-1].tolist(), path[1:].tolist())}
    corner_edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    keys = np.sort(corner_edges, axis=1)
    face_of = np.tile(np.arange(m), 3)
    order = np.lexsort((keys[:, 1], keys[:, 0]))
    keys, face_of = keys[order], face_of[order]
    same = np.all(keys[1:] == keys[:-1], axis=1)
    a, b = face_of[:-1][same], face_of[1:][same]
    shared = keys[:-1][same]
    keep = np.array([tuple(e) not in cut for e in shared.tolist()], dtype=bool)
    dual = sp.coo_matrix((np.ones(keep.sum()), (a[keep], b[keep])), shape=(m, m))
    count, label = csgraph.connected_components(dual, directed=False)
    if count != 2:
        raise AssetError(f"flatten: cutting along the midline gives {count} pieces, expected 2")
    centroid_x = vertices[faces].mean(axis=1)[:, 0]
    right_label = 0 if centroid_x[label == 0].mean() < centroid_x[label == 1].mean() else 1
    return label == right_label


def _arc_length(points: np.ndarray) -> np.ndarray:
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def half_square_boundary(vertices: np.ndarray, path: np.ndarray, half_loop: np.ndarray, u_side: float) -> tuple[np.ndarray, np.ndarray]:
    """Boundary vertices ``(B,)`` and their uv ``(B, 2)`` for one half.

    ``path`` runs top → bottom on u = 0.5; ``half_loop`` runs from the top vertex round the
    half's outer boundary to the bottom vertex and goes onto (0.5, 0) → (u_side, 0) →
    (u_side, 1) → (0.5, 1) by arc length, with the vertices nearest to a quarter and three
    quarters of its length pinned to the two corners.
    """
    s = _arc_length(vertices[path])
    path_uv = np.column_stack([np.full(len(path), 0.5), s / s[-1]])
    t = _arc_length(vertices[half_loop])
    t = t / t[-1]
    c1 = int(np.argmin(np.abs(t - 0.25)))
    c2 = int(np.argmin(np.abs(t - 0.75)))
    if not 0 < c1 < c2 < len(half_loop) - 1:
        raise AssetError(f"flatten: half boundary has too few vertices ({len(half_loop)}) to pin the corners")
    loop_uv = np.zeros((len(half_loop), 2))
    for lo, hi, start, end in ((0, c1, (0.5, 0.0), (u_side, 0.0)), (c1, c2, (u_side, 0.0), (u_side, 1.0)), (c2, len(half_loop) - 1, (u_side, 1.0), (0.5, 1.0))):
        w = (t[lo:hi + 1] - t[lo]) / (t[hi] - t[lo])
        loop_uv[lo:hi + 1] = np.asarray(start) + w[:, None] * (np.asarray(end) - np.asarray(start))
    inner = half_loop[1:-1]  # ends are the path's ends
    return np.concatenate([path, inner]), np.concatenate([path_uv, loop_uv[1:-1]])


def _half_loop(outer: np.ndarray, top: int, bottom: int, vertices: np.ndarray, side_sign: float) -> np.ndarray:
    """Outer-loop vertices from ``top`` to ``bottom`` along the side whose x has ``side_sign``."""
    outer = np.roll(outer, -int(np.flatnonzero(outer == top)[0]))
    k = int(np.flatnonzero(outer == bottom)[0])
    forward, backward = outer[: k + 1], np.concatenate([outer[:1], outer[k:][::-1]])
    if np.sign(vertices[forward[1:-1], 0].mean()) == side_sign:
        return forward
    return backward


def mean_value_laplacian(vertices: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """Floater's mean-value weights ``w_ij = (tan(a/2) + tan(b/2)) / |x_i - x_j|`` (positive)."""
    n = len(vertices)
    angles = igl.internal_angles(vertices, faces)  # (M, 3), angle at corner k
    rows, cols, data = [], [], []
    for k in range(3):
        i, j, l = faces[:, k], faces[:, (k + 1) % 3], faces[:, (k + 2) % 3]
        half_tan = np.tan(angles[:, k] / 2)
        for other in (j, l):
            rows.append(i)
            cols.append(other)
            data.append(half_tan / np.linalg.norm(vertices[i] - vertices[other], axis=1))
    w = sp.coo_matrix((np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    return (w - sp.diags(np.asarray(w.sum(axis=1)).ravel())).tocsr()


def _solve_fixed(laplacian: sp.csr_matrix, boundary: np.ndarray, boundary_uv: np.ndarray) -> np.ndarray:
    n = laplacian.shape[0]
    known = np.zeros(n, dtype=bool)
    known[boundary] = True
    uv = np.zeros((n, 2))
    uv[boundary] = boundary_uv
    inner = ~known
    rhs = -(laplacian[inner][:, known] @ uv[known])
    uv[inner] = spla.splu(laplacian[inner][:, inner].tocsc()).solve(np.ascontiguousarray(rhs))
    return uv


def _bad_triangles(uv: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Indices of folded (libigl) or collapsed (area below 1e-9 of the mean) uv triangles."""
    upright = np.column_stack([uv[:, 0], 1.0 - uv[:, 1]])
    area = igl.doublearea(upright, faces)
    collapsed = np.flatnonzero(np.abs(area) < 1e-9 * np.abs(area).mean())
    return np.union1d(igl.flipped_triangles(upright, faces), collapsed)


def count_flipped(uv: np.ndarray, faces: np.ndarray) -> int:
    """Fold-overs, counted by libigl in a y-up frame (u, 1 - v) where +z faces are counter-clockwise."""
    upright = np.column_stack([uv[:, 0], 1.0 - uv[:, 1]])
    return int(len(igl.flipped_triangles(upright, faces)))


def _flatten_half(vertices, faces, boundary, boundary_uv) -> tuple[np.ndarray, str, int, int]:
    """Harmonic map of one half (compact vertex numbering); cotangent first, mean-value fallback."""
    uv = igl.harmonic(vertices, faces, boundary, boundary_uv, 1)
    flipped_cot = count_flipped(uv, faces)
    if flipped_cot == 0:
        return uv, "cotangent", 0, 0
    uv = _solve_fixed(mean_value_laplacian(vertices, faces), boundary, boundary_uv)
    return uv, "mean-value", count_flipped(uv, faces), flipped_cot


def _sub_mesh(faces: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    used = np.unique(faces)
    local = np.full(n, -1, dtype=np.int64)
    local[used] = np.arange(len(used))
    return used, local[faces]


MODES = {
    "surface": "right half flattened, left half by mirror projection onto it",
    "topological": "right half flattened, reflected through the mirror map",
    "both-halves": "both halves flattened, mirrored boundary conditions",
}


def _square_path(t: np.ndarray) -> np.ndarray:
    """Point at parameter ``t`` in [0, 2] on (0.5, 0) → (1, 0) → (1, 1) → (0.5, 1) (lengths 0.5, 1, 0.5)."""
    t = np.clip(t, 0.0, 2.0)
    return np.column_stack([
        np.where(t < 0.5, 0.5 + t, np.where(t < 1.5, 1.0, 1.0 - (t - 1.5))),
        np.where(t < 0.5, 0.0, np.where(t < 1.5, t - 0.5, 1.0)),
    ])


def _square_parameter(uv: np.ndarray) -> np.ndarray:
    """Parameter in [0, 2] of the nearest point on the left half-square's outer path."""
    u, v = np.clip(uv[:, 0], 0.5, 1.0), np.clip(uv[:, 1], 0.0, 1.0)
    candidates = np.stack([u - 0.5, 0.5 + v, 1.5 + (1.0 - u)], axis=1)  # top, right side, bottom
    distance = np.stack([uv[:, 1] - 0.0, 1.0 - uv[:, 0], 1.0 - uv[:, 1]], axis=1)
    return candidates[np.arange(len(uv)), np.argmin(np.abs(distance), axis=1)]


def _repair_folds(uv, faces, laplacian, free, fixed, rounds: int = 6) -> np.ndarray:
    """Re-solve ``free`` vertices (and the 1-rings of folded triangles) harmonically, others fixed."""
    adjacency = _edge_graph(faces, len(uv))
    free = free & ~fixed
    for _ in range(rounds):
        if free.any():
            uv = _solve_fixed(laplacian, np.flatnonzero(~free), uv[~free])
        folded = _bad_triangles(uv, faces)
        if len(folded) == 0:
            break
        ring = np.zeros(len(uv), dtype=bool)
        ring[faces[folded].ravel()] = True
        ring |= np.asarray(adjacency[ring].sum(axis=0)).ravel() > 0
        free = (free | ring) & ~fixed
    return uv


def _mirror_by_surface(surface, faces, right, path, outer, uv, laplacian, synthetic) -> np.ndarray | None:
    """uv of the left half: each left vertex takes the mirrored uv of its reflection's closest
    point on the right half (``surface`` is the real, centred mean). Outer-boundary vertices
    are snapped onto the half square's sides in boundary order, two of them pinned to the
    corners. Vertices not on the source surface (``synthetic``, e.g. a closed mouth) and the
    neighbourhoods of any folded triangle are then re-solved harmonically with the rest fixed.
    Returns None when the boundary cannot be snapped in order."""
    right_vertices = np.unique(faces[right])
    left_only = np.setdiff1d(np.unique(faces[~right]), right_vertices)
    right_faces = faces[right]
    query = surface[left_only] * np.array([-1.0, 1.0, 1.0])
    _, face, closest = igl.point_mesh_squared_distance(query, surface, right_faces)
    corners = right_faces[face]
    bary = igl.barycentric_coordinates(closest, surface[corners[:, 0]], surface[corners[:, 1]], surface[corners[:, 2]])
    projected = np.einsum("pk,pkd->pd", bary, uv[corners])
    out = uv.copy()
    out[left_only] = np.column_stack([1.0 - projected[:, 0], projected[:, 1]])
    loop = _half_loop(outer, int(path[0]), int(path[-1]), surface, 1.0)[1:-1]
    t = _square_parameter(out[loop])
    if np.any(np.diff(t) <= 0):
        return None
    for corner in (0.5, 1.5):
        t[int(np.argmin(np.abs(t - corner)))] = corner
    if np.any(np.diff(t) <= 0):
        return None
    out[loop] = _square_path(t)
    fixed = np.ones(len(uv), dtype=bool)
    fixed[left_only] = False
    fixed[loop] = True
    return _repair_folds(out, faces, laplacian, synthetic & ~fixed, fixed)


def symmetric_embedding(vertices: np.ndarray, faces: np.ndarray, mirror: np.ndarray, symmetric: bool,
                        surface: np.ndarray | None = None, mode: str = "surface", synthetic: np.ndarray | None = None) -> Embedding:
    """The symmetric conformal Tutte embedding ``uv (N, 2)`` of a centred face disk.

    Args:
        vertices: ``(N, 3)`` mm, mirror plane x = 0 (use the symmetrised mean).
        faces: ``(M, 3)`` one manifold disk, normals towards +z.
        mirror: ``(N,)`` mirror map.
        symmetric: the mesh is topologically symmetric under ``mirror`` (flatten one half, reflect).
        surface: ``(N, 3)`` the real centred mean for the ``surface`` mode (default ``vertices``).
        synthetic: ``(N,)`` bool, vertices not on the source surface (closed holes).
        mode: one of ``MODES``. ``surface`` (default) mirrors the right half's embedding onto the
            left half through the geometry, so grid mirror pairs are mirror points of the surface
            (smallest mirror error); it falls back to ``topological`` (symmetric meshes) or
            ``both-halves`` when that would fold a triangle or disorder the boundary.
    """
    if mode not in MODES:
        raise AssetError(f"flatten: unknown mirror mode {mode!r}; known: {', '.join(MODES)}")
    if mode == "topological" and not symmetric:
        raise AssetError("flatten: mirror mode 'topological' needs a topologically symmetric mesh")
    surface = vertices if surface is None else surface
    synthetic = np.zeros(len(vertices), dtype=bool) if synthetic is None else synthetic
    n = len(vertices)
    path = midline_path(vertices, faces, mirror, symmetric)
    right = split_halves(vertices, faces, path)
    outer = boundary_loops(faces)[0]
    uv = np.full((n, 2), np.nan)
    results = []
    one_half = (symmetric and mode != "both-halves") or mode == "surface"
    halves = [(right, -1.0, 0.0)] if one_half else [(right, -1.0, 0.0), (~right, 1.0, 1.0)]
    for face_mask, side_sign, u_side in halves:
        used, local_faces = _sub_mesh(faces[face_mask], n)
        loop = _half_loop(outer, int(path[0]), int(path[-1]), vertices, side_sign)
        boundary, boundary_uv = half_square_boundary(vertices, path, loop, u_side)
        local = np.full(n, -1, dtype=np.int64)
        local[used] = np.arange(len(used))
        if (local[boundary] < 0).any():
            raise AssetError("flatten: a boundary vertex of a half is in none of its faces")
        half_uv, weights, flipped, flipped_cot = _flatten_half(vertices[used], local_faces, local[boundary], boundary_uv)
        uv[used] = half_uv
        results.append((weights, flipped, flipped_cot))
    used_mode = mode
    if mode == "surface":
        mirrored_uv = _mirror_by_surface(surface, faces, right, path, outer, uv, mean_value_laplacian(vertices, faces), synthetic)
        if mirrored_uv is not None and len(_bad_triangles(mirrored_uv, faces)) == 0:
            uv = mirrored_uv
        else:
            fallback = symmetric_embedding(vertices, faces, mirror, symmetric, surface, "topological" if symmetric else "both-halves", synthetic)
            fallback.mode += " (surface mirroring would fold)"
            return fallback
    elif one_half:
        left_vertices = np.setdiff1d(np.unique(faces[~right]), path)
        source = mirror[left_vertices]
        uv[left_vertices] = np.column_stack([1.0 - uv[source, 0], uv[source, 1]])
        used_mode = "topological"
    else:
        used_mode = "both-halves"
    if np.isnan(uv).any():
        raise AssetError(f"flatten: {int(np.isnan(uv[:, 0]).sum())} vertices received no uv")
    weights = "cotangent" if all(r[0] == "cotangent" for r in results) else "mean-value"
    return Embedding(
        uv=uv,
        midline=path,
        weights=weights,
        flipped=count_flipped(uv, faces),
        flipped_cotangent=sum(r[2] for r in results),
        mode=MODES[used_mode] if used_mode in MODES else used_mode,
    )
