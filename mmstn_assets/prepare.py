"""Stage 1 (``mmstn-assets flatten``): source model → centred, hole-closed, flattened model.

Functional core: ``prepare(model, n_identity, n_expression)`` returns a ``PreparedModel``
(arrays over the closed mesh's N' vertices) that ``remesh`` turns into a geometry image.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from . import __version__, flatten, symmetry, topology
from .errors import AssetError
from .landmark_sets import AFLW21_FROM_IBUG, IBUG68_INNER_CORNERS, INNER_CORNER_T
from .linear_model import LinearFaceModel
from .merge import merged_basis


@dataclasses.dataclass
class PreparedLandmarks:
    names: list[str]
    vertex: np.ndarray  # (L,) source vertex, -1 for derived or undefined points
    uv: np.ndarray  # (L, 2)
    available: np.ndarray  # (L,) bool


@dataclasses.dataclass
class PreparedModel:
    """The flatten stage's result: everything ``remesh`` needs, on the closed mesh."""

    vertices: np.ndarray  # (N', 3) centred mean, mm
    basis: np.ndarray  # (D, N', 3) mm per unit alpha
    basis_names: list[str]
    n_identity: int
    n_expression: int
    faces: np.ndarray  # (M', 3)
    fill_face: np.ndarray  # (M',) bool
    n_original: int
    mirror: np.ndarray  # (N',)
    uv: np.ndarray  # (N', 2)
    landmarks: dict[str, PreparedLandmarks]
    source: str
    provenance: dict
    report: dict
    contours: dict | None = None  # eos outline vertex lists {"right", "left"} (n,) int64


def _landmark_sets(model: LinearFaceModel, uv: np.ndarray) -> dict[str, PreparedLandmarks]:
    sets = {}
    for name, (names, vertex) in model.landmarks.items():
        available = vertex >= 0
        points = np.where(available[:, None], uv[np.maximum(vertex, 0)], 0.5)
        sets[name] = PreparedLandmarks(list(names), vertex.copy(), points, available)
    if "ibug68" in sets:  # inner mouth corners a closed-mouth mesh leaves unmapped (the SFM)
        ibug = sets["ibug68"]
        for point, corner, inner in IBUG68_INNER_CORNERS:
            p, c, m = point - 1, corner - 1, np.asarray(inner, dtype=np.int64) - 1
            if not ibug.available[p] and ibug.available[c] and bool(ibug.available[m].all()):
                ibug.uv[p] = ibug.uv[c] + INNER_CORNER_T * (ibug.uv[m].mean(axis=0) - ibug.uv[c])
                ibug.available[p] = True
    if "ibug68" in sets and "aflw21" not in sets:
        ibug = sets["ibug68"]
        names, points, available = [], [], []
        for aflw_name, members in AFLW21_FROM_IBUG:
            index = np.asarray(members, dtype=np.int64) - 1
            ok = len(index) > 0 and bool(ibug.available[index].all())
            names.append(aflw_name)
            points.append(ibug.uv[index].mean(axis=0) if ok else np.array([0.5, 0.5]))
            available.append(ok)
        sets["aflw21"] = PreparedLandmarks(names, np.full(21, -1, dtype=np.int64), np.asarray(points), np.asarray(available))
    return sets


def prepare(model: LinearFaceModel, n_identity: int = 5, n_expression: int = 5, progress=None, mirror_mode: str = "surface",
            uv: np.ndarray | None = None) -> PreparedModel:
    """Merge, close holes, extend, centre, find the mirror map and flatten (see ``_prepare``).

    ``uv``: optional ``(N, 2)`` embedding of the source vertices (our convention: u = 0 the
    subject's right, v = 0 the forehead) used instead of computing one; vertices added by hole
    closing get theirs by Laplace extension of ``uv``. A failed step's error names the source's
    first input file (the mesh or the model file).
    """
    try:
        return _prepare(model, n_identity, n_expression, progress, mirror_mode, uv)
    except AssetError as err:
        if err.path is not None or not model.inputs:
            raise
        raise AssetError(str(err), model.inputs[0]["path"]) from None


def given_embedding(uv: np.ndarray, faces: np.ndarray) -> flatten.Embedding:
    """An ``Embedding`` record for a precomputed ``uv (N, 2)``: midline u = 0.5, flips counted by flatten."""
    flipped = flatten.count_flipped(uv, np.asarray(faces, dtype=np.int64))
    midline = np.flatnonzero(np.abs(uv[:, 0] - 0.5) < 1e-12)
    return flatten.Embedding(uv=uv, midline=midline, weights="given", flipped=flipped,
                             flipped_cotangent=flipped, mode="given embedding (--uv)")


def _check_uv(uv, n: int) -> np.ndarray:
    uv = np.asarray(uv, dtype=np.float64)
    if uv.shape != (n, 2):
        raise AssetError(f"--uv: the embedding must be ({n}, 2) for the {n}-vertex source mesh, got {uv.shape}")
    if not np.isfinite(uv).all() or uv.min() < -1e-9 or uv.max() > 1 + 1e-9:
        raise AssetError("--uv: the embedding must be finite and lie in the unit square")
    return np.clip(uv, 0.0, 1.0)


def _prepare(model: LinearFaceModel, n_identity: int, n_expression: int, progress, mirror_mode: str, given_uv=None) -> PreparedModel:
    """Merge, close holes, extend, centre, find the mirror map and flatten.

    Args:
        model: a validated source model.
        n_identity, n_expression: components kept (identity first).
        progress: optional callable(str) told the name of each step.
    """
    step = progress or (lambda _name: None)
    step("merge")
    basis, basis_names = merged_basis(model, n_identity, n_expression)
    step("topology")
    topology.require_manifold_surface(model.vertices, model.faces)
    step("symmetry")
    mirror, plane, symmetric = symmetry.mirror_map(model.vertices, model.faces, model.mirror_hint)
    move = symmetry.centring(model.vertices, plane)
    step("close holes")
    closed = topology.close_holes(model.faces, model.n_vertices, mirror if symmetric else None)
    closed.faces, ears_flipped = topology.flip_ears(closed.faces)
    n = closed.n_vertices
    known = np.arange(n) < model.n_vertices
    fields = np.zeros((n, 3 * (1 + len(basis))))
    fields[: model.n_vertices] = np.concatenate([model.vertices[None], basis]).transpose(1, 0, 2).reshape(model.n_vertices, -1)
    laplacian = topology.graph_laplacian(closed.faces, n)
    extended = topology.laplace_extend(laplacian, known, fields).reshape(n, 1 + len(basis), 3).transpose(1, 0, 2)
    vertices = move.apply(extended[0])
    basis = move.apply_vectors(extended[1:])
    # a hole whose mirror image is another hole (or a midline hole without two mirror-fixed rim
    # vertices) is not filled symmetrically: the closed mesh then takes the geometric path
    symmetric = symmetric and closed.mirror is not None and symmetry.is_face_symmetric(closed.faces, closed.mirror)
    if symmetric:
        mirror = closed.mirror
        geometry = symmetry.symmetrise(vertices, mirror)
    else:
        _, mirror = cKDTree(vertices).query(vertices * np.array([-1.0, 1.0, 1.0]))
        geometry = vertices
    step("flatten")
    if given_uv is None:
        embedding = flatten.symmetric_embedding(geometry, closed.faces, mirror, symmetric, surface=vertices, mode=mirror_mode, synthetic=~known)
    else:
        full_uv = np.zeros((n, 2))
        full_uv[: model.n_vertices] = _check_uv(given_uv, model.n_vertices)
        embedding = given_embedding(topology.laplace_extend(laplacian, known, full_uv), closed.faces)
    landmarks = _landmark_sets(model, embedding.uv)
    mirror_gap = np.linalg.norm(vertices[: model.n_vertices] * [-1, 1, 1] - vertices[mirror[: model.n_vertices]], axis=1)
    report = {
        "symmetric_topology": symmetric,
        "mirror_mode": embedding.mode,
        "weights": embedding.weights,
        "flipped_triangles": embedding.flipped,
        "flipped_triangles_cotangent": embedding.flipped_cotangent,
        "holes_closed": closed.holes,
        "ears_flipped": ears_flipped,
        "new_vertices": n - model.n_vertices,
        "midline_vertices": int(len(embedding.midline)),
        "source_mirror_gap_mm": {"median": float(np.median(mirror_gap)), "p95": float(np.percentile(mirror_gap, 95))},
    }
    provenance = {
        "tool": f"mmstn_assets {__version__}",
        "source": model.source,
        "inputs": model.inputs,
        "parameters": {**model.parameters, "n_identity": n_identity, "n_expression": n_expression,
                       "hole_fill": "concentric rings + fan, uniform-Laplacian extension",
                       **({"uv": "given"} if given_uv is not None else {})},
        "centring": {**move.as_dict(), "mirror_plane_normal": plane.normal.tolist(), "mirror_plane_offset_mm": plane.offset},
    }
    return PreparedModel(
        vertices=vertices, basis=basis, basis_names=basis_names, n_identity=n_identity, n_expression=n_expression,
        faces=closed.faces, fill_face=closed.fill_face, n_original=model.n_vertices, mirror=np.asarray(mirror, dtype=np.int64),
        uv=embedding.uv, landmarks=landmarks, source=model.source, provenance=provenance, report=report,
        contours=model.contours,
    )
