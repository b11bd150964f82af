"""Mesh topology: disk check, hole closing that keeps mirror symmetry, Laplace extension.

Arrays: ``vertices (N, 3) float`` mm, ``faces (M, 3) int``, ``mirror (N,) int``.

Why our own hole filler: pymeshlab's ``meshing_close_holes`` triangulates a hole without
regard to the mirror map, which breaks the topological symmetry that lets us flatten one half
of the face and reflect it. ``close_holes`` fills each inner boundary loop with concentric
rings of new vertices and a central fan, choosing quad diagonals mirror-consistently, so a
symmetric mesh stays symmetric. New vertex positions (and every basis component) come from
``laplace_extend``. pymeshlab does the topological validation.
"""

from __future__ import annotations

import dataclasses

import igl
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import AssetError


def topological_measures(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """pymeshlab's topological measures (components, manifoldness, boundary loops, genus)."""
    import pymeshlab

    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(vertices, dtype=np.float64), face_matrix=np.asarray(faces, dtype=np.int32)))
    return dict(meshes.get_topological_measures())


def require_manifold_surface(vertices: np.ndarray, faces: np.ndarray, path=None) -> dict:
    """Raise AssetError unless the mesh is one connected, two-manifold surface with a boundary."""
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    if not used.all():
        raise AssetError(f"mesh has {int((~used).sum())} vertices in no triangle", path)
    measures = topological_measures(vertices, faces)
    edge_manifold = bool(igl.is_edge_manifold(np.asarray(faces, dtype=np.int64))[0])
    if measures["non_two_manifold_edges"] or measures["non_two_manifold_vertices"] or not edge_manifold:
        raise AssetError(
            f"mesh is not manifold ({measures['non_two_manifold_edges']} non-manifold edges, "
            f"{measures['non_two_manifold_vertices']} non-manifold vertices)", path)
    if measures["connected_components_number"] != 1:
        raise AssetError(f"mesh has {measures['connected_components_number']} connected components, expected 1", path)
    if measures["boundary_edges"] == 0:
        raise AssetError("mesh is closed, expected a disk with an outer boundary", path)
    return measures


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Boundary loops, longest (the outer boundary) first."""
    loops = [np.asarray(loop, dtype=np.int64) for loop in igl.boundary_loop_all(np.asarray(faces, dtype=np.int64))]
    return sorted(loops, key=len, reverse=True)


@dataclasses.dataclass
class ClosedMesh:
    """Result of ``close_holes``: ``faces`` over ``n_original + n_new`` vertices."""

    faces: np.ndarray  # (M', 3)
    n_original: int
    n_vertices: int
    fill_face: np.ndarray  # (M',) bool, True for faces inside a closed hole
    mirror: np.ndarray | None  # (N',) mirror map extended to the new vertices
    holes: list[int]  # rim length of each closed hole


def _oriented_like_neighbour(faces: np.ndarray, rim: np.ndarray) -> bool:
    """True when the mesh contains the directed edge rim[1] -> rim[0] (so fill faces use rim[0] -> rim[1])."""
    a, b = rim[0], rim[1]
    directed = faces[:, [0, 1, 2]], faces[:, [1, 2, 0]]
    has_ab = np.any((directed[0] == a) & (directed[1] == b))
    return not has_ab


def close_holes(faces: np.ndarray, n_vertices: int, mirror: np.ndarray | None = None, rings: int | None = None) -> ClosedMesh:
    """Close every inner boundary loop with rings of new vertices and a central fan.

    Args:
        faces: ``(M, 3)`` triangles of a manifold disk with holes.
        n_vertices: N.
        mirror: optional ``(N,)`` mirror map; when given, rings inherit it and quad diagonals
            are mirrored, so a symmetric mesh stays symmetric.
        rings: rings per hole; default ``max(1, len(rim) // 16)``.

    Returns:
        ``ClosedMesh``; new vertex ``n_original + j`` has no position yet (see ``laplace_extend``).
    """
    faces = np.asarray(faces, dtype=np.int64)
    loops = boundary_loops(faces)
    new_faces = [faces]
    fill = [np.zeros(len(faces), dtype=bool)]
    mirror_out = None if mirror is None else list(np.asarray(mirror, dtype=np.int64))
    next_vertex = n_vertices
    holes = []
    for rim in loops[1:]:
        length = len(rim)
        holes.append(length)
        if not _oriented_like_neighbour(faces, rim):
            rim = rim[::-1].copy()
        position = {int(v): i for i, v in enumerate(rim)}
        k = rings if rings is not None else max(1, length // 16)
        ring_ids = [rim] + [next_vertex + j * length + np.arange(length) for j in range(k)]
        centre = next_vertex + k * length
        next_vertex = centre + 1
        # side[i] of rim edge (i, i+1): +1 on one arc between the mirror-fixed rim vertices, -1 on the other
        side = np.ones(length, dtype=np.int64)
        if mirror is not None:
            rim_mirror = np.array([position.get(int(mirror[v]), -1) for v in rim])
            fixed = np.flatnonzero(rim_mirror == np.arange(length))
            if (rim_mirror >= 0).all() and len(fixed) == 2:
                start, stop = fixed
                arc = (np.arange(length) - start) % length < (stop - start) % length
                side = np.where(arc, 1, -1)
            for j in range(1, k + 1):
                for i in range(length):
                    mirror_out.append(int(ring_ids[j][rim_mirror[i]]) if rim_mirror[i] >= 0 else int(ring_ids[j][i]))
            mirror_out.append(centre)
        tris = []
        for j in range(k):
            outer, inner = ring_ids[j], ring_ids[j + 1]
            for i in range(length):
                a, b = outer[i], outer[(i + 1) % length]
                c, d = inner[(i + 1) % length], inner[i]
                if side[i] > 0:
                    tris += [(a, b, c), (a, c, d)]
                else:
                    tris += [(a, b, d), (b, c, d)]
        innermost = ring_ids[k]
        tris += [(innermost[i], innermost[(i + 1) % length], centre) for i in range(length)]
        new_faces.append(np.asarray(tris, dtype=np.int64))
        fill.append(np.ones(len(tris), dtype=bool))
    return ClosedMesh(
        faces=np.concatenate(new_faces),
        n_original=n_vertices,
        n_vertices=next_vertex,
        fill_face=np.concatenate(fill),
        mirror=None if mirror_out is None else np.asarray(mirror_out, dtype=np.int64),
        holes=holes,
    )


def graph_laplacian(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Uniform (combinatorial) Laplacian ``D - A`` (N, N)."""
    adjacency = igl.adjacency_matrix(np.asarray(faces, dtype=np.int64)).astype(np.float64)
    adjacency.resize((n_vertices, n_vertices))
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    return (sp.diags(degree) - adjacency).tocsr()


def laplace_extend(laplacian: sp.spmatrix, known: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Solve ``L x = 0`` on the unknown vertices with ``x[known] = values[known]`` fixed.

    Args:
        laplacian: ``(N, N)`` Laplacian (uniform or cotangent; any sign convention).
        known: ``(N,)`` bool, True where the value is given.
        values: ``(N, C)`` values; rows of unknown vertices are ignored.

    Returns:
        ``(N, C)``: the discrete harmonic extension (linear in ``values``).
    """
    values = np.asarray(values, dtype=np.float64)
    unknown = ~known
    if not unknown.any():
        return values.copy()
    laplacian = sp.csr_matrix(laplacian)
    l_uu = laplacian[unknown][:, unknown].tocsc()
    l_uk = laplacian[unknown][:, known]
    rhs = -(l_uk @ values[known])
    try:
        solved = spla.splu(l_uu).solve(np.ascontiguousarray(rhs))
    except RuntimeError as err:
        raise AssetError(f"laplace fill: singular system ({err}); a filled region touches no known vertex") from None
    out = values.copy()
    out[unknown] = solved
    return out


def flip_ears(faces: np.ndarray) -> tuple[np.ndarray, int]:
    """Flip the inner edge of every "ear" (a triangle whose apex is in no other triangle).

    An ear's three vertices are consecutive on the outer boundary, so the square boundary of
    the flattening puts them on one line unless its apex is a corner: a zero-area uv triangle.
    Flipping its inner edge (a, c) with the neighbour (a, c, d) gives (a, b, d), (b, c, d).
    Only flips towards an interior vertex ``d`` are made, so no new ear appears and the loop
    ends. Mirror ears are flipped alike, so a symmetric mesh stays symmetric. Returns the new faces
    ``(M, 3)`` and the number of flips.
    """
    faces = np.array(faces, dtype=np.int64)
    flips = 0
    for _ in range(len(faces)):
        count = np.bincount(faces.ravel(), minlength=faces.max() + 1)
        boundary = np.zeros(len(count), dtype=bool)
        for loop in boundary_loops(faces):
            boundary[loop] = True
        is_ear = boundary[faces].all(axis=1)[:, None] & (count[faces] == 1)  # (M, 3) apex flags
        ears = list(zip(*np.nonzero(is_ear)))
        done = 0
        for f, k in ears:
            b, c, a = faces[f, k], faces[f, (k + 1) % 3], faces[f, (k + 2) % 3]  # ear (a, b, c), apex b
            # the neighbour holds the directed edge c -> a... or a -> c, depending on orientation
            for g in np.flatnonzero((faces == a).any(1) & (faces == c).any(1)):
                if g == f:
                    continue
                d = int(np.setdiff1d(faces[g], [a, c])[0])
                if boundary[d] or ((faces == b).any(1) & (faces == d).any(1)).any():
                    break  # only flip towards an interior vertex (no new ear, no duplicate edge)
                faces[f] = (a, b, d)
                faces[g] = (b, c, d)
                flips += 1
                done += 1
                break
        if done == 0:
            break
    return faces, flips
