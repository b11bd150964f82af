"""Bilateral symmetry of a face mesh: mirror map, mirror plane, centring, symmetrisation.

Arrays: ``vertices (N, 3) float`` mm, ``faces (M, 3) int``, ``mirror (N,) int`` with
``mirror[i]`` the vertex that is the reflection of vertex ``i`` (``mirror[mirror] == id``).

The mirror map is a *topological* symmetry when it maps every face onto a face; the SFM is such
a mesh (its 845-vertex reference symmetry extends to all 3448 vertices). We find it by seeding
with mutual nearest neighbours of the reflected vertices (or a source's hint) and propagating
over the vertex graph: the mirror of ``v`` must be adjacent to the mirrors of ``v``'s
neighbours.
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from . import tolerances


@dataclasses.dataclass(frozen=True)
class MirrorPlane:
    """The plane ``normal · x = offset`` (unit normal pointing to the subject's left, +x)."""

    normal: np.ndarray
    offset: float

    def reflect(self, points: np.ndarray) -> np.ndarray:
        return points - 2.0 * ((points @ self.normal) - self.offset)[:, None] * self.normal


def fit_mirror_plane(vertices: np.ndarray, mirror: np.ndarray) -> MirrorPlane:
    """Least-squares mirror plane of the pairs ``(i, mirror[i])``.

    The normal is the principal direction of the differences ``x_i - x_mirror(i)``; the offset
    is the median of the midpoints' projections (robust to a few bad pairs).
    """
    diff = vertices - vertices[mirror]
    _, vectors = np.linalg.eigh(diff.T @ diff)
    normal = vectors[:, -1]
    if normal[0] < 0:
        normal = -normal
    midpoints = 0.5 * (vertices + vertices[mirror])
    return MirrorPlane(normal=normal, offset=float(np.median(midpoints @ normal)))


def _adjacency(faces: np.ndarray, n: int) -> sp.csr_matrix:
    i = faces[:, [0, 1, 2, 1, 2, 0]].ravel()
    j = faces[:, [1, 2, 0, 0, 1, 2]].ravel()
    adjacency = sp.coo_matrix((np.ones(len(i), dtype=np.int8), (i, j)), shape=(n, n)).tocsr()
    adjacency.data[:] = 1
    return adjacency


def _propagate(mirror: np.ndarray, adjacency: sp.csr_matrix, reflected: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Fill ``mirror == -1`` entries from their neighbours (a work queue, linear in N).

    The mirror of ``v`` must be adjacent to (or be) the mirror of every neighbour of ``v`` whose
    mirror is known. A vertex with exactly one free candidate is assigned at once; ambiguous
    vertices wait until the queue is empty, then the one with the fewest candidates is resolved
    by the distance of the candidates to its reflection.
    """
    mirror = mirror.copy()
    indptr, indices = adjacency.indptr, adjacency.indices
    neighbours = lambda v: indices[indptr[v]:indptr[v + 1]]  # noqa: E731

    def candidates(v):
        known = [mirror[w] for w in neighbours(v) if mirror[w] >= 0]
        if not known:
            return []
        pool = set(neighbours(known[0]).tolist()) | {int(known[0])}
        for k in known[1:]:
            pool &= set(neighbours(k).tolist()) | {int(k)}
        return [c for c in pool if mirror[c] < 0 or mirror[c] == v]

    def assign(v, pool):
        best = min(pool, key=lambda c: float(np.sum((vertices[c] - reflected[v]) ** 2)))
        mirror[v] = best
        mirror[best] = v
        return [int(w) for w in np.concatenate([neighbours(v), neighbours(best)]) if mirror[w] < 0]

    queue = collections.deque(int(v) for v in np.flatnonzero(mirror < 0))
    waiting: dict[int, int] = {}
    while queue or waiting:
        if not queue:
            v = min(waiting, key=waiting.get)
            del waiting[v]
            pool = candidates(v)
            if mirror[v] < 0 and pool:
                queue.extend(assign(v, pool))
            continue
        v = queue.popleft()
        if mirror[v] >= 0:
            continue
        pool = candidates(v)
        if len(pool) == 1:
            waiting.pop(v, None)
            queue.extend(assign(v, pool))
        elif pool:
            waiting[v] = len(pool)
    return mirror


def _unsettle(mirror: np.ndarray, faces: np.ndarray, adjacency: sp.csr_matrix) -> np.ndarray:
    """Forget the mirror of vertices in faces that do not map onto faces, with their 1-rings."""
    safe = np.where(mirror >= 0, mirror, 0)
    n = len(mirror)
    bad_face = ~np.isin(_face_keys(safe[faces], n), _face_keys(faces, n)) | (mirror[faces] < 0).any(axis=1)
    bad = np.zeros(len(mirror), dtype=bool)
    bad[faces[bad_face].ravel()] = True
    bad |= np.asarray(adjacency[bad].sum(axis=0)).ravel() > 0
    out = mirror.copy()
    partners = out[bad]
    out[bad] = -1
    out[partners[partners >= 0]] = -1
    return out


def _consistent_seeds(seed: np.ndarray, adjacency: sp.csr_matrix) -> np.ndarray:
    """Drop seed pairs whose known neighbours do not map to neighbours of the mirror."""
    seed = seed.copy()
    coo = adjacency.tocoo()
    for _ in range(20):
        both = (seed[coo.row] >= 0) & (seed[coo.col] >= 0)
        rows, cols = coo.row[both], coo.col[both]
        if len(rows) == 0:
            break
        ok = np.asarray(adjacency[seed[rows], seed[cols]]).ravel() > 0
        bad = np.zeros(len(seed), dtype=bool)
        np.logical_or.at(bad, rows[~ok], True)
        np.logical_or.at(bad, cols[~ok], True)
        if not bad.any():
            break
        partners = seed[bad]
        seed[bad] = -1
        seed[partners[partners >= 0]] = -1
    return seed


def _is_involution(mirror: np.ndarray) -> bool:
    return bool((mirror >= 0).all() and (mirror[mirror] == np.arange(len(mirror))).all())


def _face_keys(faces: np.ndarray, n: int) -> np.ndarray:
    """One int64 per triangle, independent of its vertex order (n**3 < 2**63 for n < 2 million)."""
    ordered = np.sort(np.asarray(faces, dtype=np.int64), axis=1)
    return (ordered[:, 0] * n + ordered[:, 1]) * n + ordered[:, 2]


def is_face_symmetric(faces: np.ndarray, mirror: np.ndarray) -> bool:
    """True when the mirror map sends every triangle onto a triangle of the mesh."""
    if (mirror < 0).any():
        return False
    n = len(mirror)
    return bool(np.isin(_face_keys(mirror[faces], n), _face_keys(faces, n)).all())


def mirror_map(vertices: np.ndarray, faces: np.ndarray, hint: np.ndarray | None = None) -> tuple[np.ndarray, MirrorPlane, bool]:
    """Vertex mirror map of a face mesh.

    Args:
        vertices: ``(N, 3)`` mm. faces: ``(M, 3)``.
        hint: optional ``(N,)`` partial map from the source (-1 where unknown).

    Returns:
        ``mirror (N,)``, the fitted ``MirrorPlane`` and ``topological`` (True when the map is
        an involution that maps faces to faces). When no topological map exists the returned
        map is the nearest reflected vertex (a geometric map) and ``topological`` is False.
    """
    n = len(vertices)
    tree = cKDTree(vertices)
    plane = MirrorPlane(normal=np.array([1.0, 0.0, 0.0]), offset=float(np.median(vertices[:, 0])))
    for _ in range(tolerances.MIRROR_PLANE_ITERATIONS):
        _, nearest = tree.query(plane.reflect(vertices))
        plane = fit_mirror_plane(vertices, nearest)
    reflected = plane.reflect(vertices)
    distance, nearest = tree.query(reflected)
    edge = np.median(np.linalg.norm(vertices[faces[:, 0]] - vertices[faces[:, 1]], axis=1))

    seed = np.full(n, -1, dtype=np.int64)
    if hint is not None:
        listed = hint >= 0
        seed[listed] = hint[listed]
        seed[hint[listed]] = np.flatnonzero(listed)
    else:
        mutual = (nearest[nearest] == np.arange(n)) & (distance < tolerances.MIRROR_SEED_EDGE_FRACTION * edge)
        seed[mutual] = nearest[mutual]
    adjacency = _adjacency(faces, n)
    if hint is None:
        seed = _consistent_seeds(seed, adjacency)
    mirror = _propagate(seed, adjacency, reflected, vertices)
    for _ in range(tolerances.MIRROR_REPAIR_ROUNDS):
        if _is_involution(mirror) and is_face_symmetric(faces, mirror):
            break
        mirror = _propagate(_unsettle(mirror, faces, adjacency), adjacency, reflected, vertices)
    topological = bool(_is_involution(mirror) and is_face_symmetric(faces, mirror))
    if not topological:
        mirror = nearest
    plane = fit_mirror_plane(vertices, mirror)
    return mirror, plane, topological


def rotation_to_x(normal: np.ndarray) -> np.ndarray:
    """The smallest rotation ``(3, 3)`` taking unit ``normal`` to +x."""
    target = np.array([1.0, 0.0, 0.0])
    axis = np.cross(normal, target)
    sin, cos = np.linalg.norm(axis), float(normal @ target)
    if sin < 1e-15:
        return np.eye(3)
    k = axis / sin
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + sin * kx + (1 - cos) * (kx @ kx)


@dataclasses.dataclass(frozen=True)
class Centring:
    """``x_centred = rotation @ x + translation`` (mm)."""

    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, vertices: np.ndarray) -> np.ndarray:
        return vertices @ self.rotation.T + self.translation

    def apply_vectors(self, basis: np.ndarray) -> np.ndarray:
        return basis @ self.rotation.T

    def as_dict(self) -> dict:
        return {"rotation": self.rotation.tolist(), "translation_mm": self.translation.tolist()}


def centring(vertices: np.ndarray, plane: MirrorPlane) -> Centring:
    """Rigid motion putting the mirror plane at x = 0 and the centroid at y = z = 0."""
    rotation = rotation_to_x(plane.normal)
    rotated = vertices @ rotation.T
    centroid = rotated.mean(0)
    translation = np.array([-plane.offset, -centroid[1], -centroid[2]])
    return Centring(rotation=rotation, translation=translation)


def symmetrise(vertices: np.ndarray, mirror: np.ndarray) -> np.ndarray:
    """Exactly mirror-symmetric copy (about x = 0) of centred ``vertices``: mean with reflected mirror."""
    reflect = np.array([-1.0, 1.0, 1.0])
    symmetric = 0.5 * (vertices + vertices[mirror] * reflect)
    fixed = mirror == np.arange(len(mirror))
    symmetric[fixed, 0] = 0.0
    return symmetric
