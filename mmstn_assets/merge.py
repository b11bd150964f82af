"""Merge identity and expression bases into one basis with alpha ~ N(0, I).

Arrays: ``basis (K, N, 3)`` in mm per unit coefficient.
"""

from __future__ import annotations

import numpy as np

from .errors import AssetError
from .linear_model import LinearFaceModel


def blendshape_basis(offsets: np.ndarray, names: list[str]) -> tuple[np.ndarray, list[str]]:
    """Orthogonal expression basis from blendshapes, scaled so alpha ~ N(0, I).

    Args:
        offsets: ``(S, N, 3)`` blendshape displacements from the neutral face, mm.
        names: ``S`` blendshape names (recorded in the provenance, not in the components).

    Returns:
        ``(S, N, 3)`` components ``E_k = sigma_k v_k`` and names ``exp00..``, where
        ``v_k`` are the right singular vectors of the ``(S, 3N)`` offset matrix and
        ``sigma_k = s_k / sqrt(S)``. Convention: the blendshapes are treated as S samples of
        expression about the neutral face (uncentred PCA), so for alpha ~ N(0, I) the
        displacement covariance equals ``(1/S) sum_i b_i b_i^T``; alpha_k = 1 is one RMS
        standard deviation of the S blendshapes along direction k. Each component's sign is
        chosen so that it correlates positively with the sum of the blendshapes.
    """
    offsets = np.asarray(offsets, dtype=np.float64)
    s, n, _ = offsets.shape
    matrix = offsets.reshape(s, 3 * n)
    _, singular, vt = np.linalg.svd(matrix, full_matrices=False)  # (S,), (S, 3N)
    total = matrix.sum(0)
    signs = np.where(vt @ total < 0, -1.0, 1.0)
    components = (signs * singular / np.sqrt(s))[:, None] * vt
    return components.reshape(s, n, 3), [f"exp{k:02d}" for k in range(s)]


def merged_basis(model: LinearFaceModel, n_identity: int, n_expression: int) -> tuple[np.ndarray, list[str]]:
    """``(n_identity + n_expression, N, 3)`` basis, identity first, and its names."""
    if not 0 <= n_identity <= len(model.identity):
        raise AssetError(f"n_identity must be in 0..{len(model.identity)}, got {n_identity}")
    if not 0 <= n_expression <= len(model.expression):
        raise AssetError(f"n_expression must be in 0..{len(model.expression)}, got {n_expression}")
    basis = np.concatenate([model.identity[:n_identity], model.expression[:n_expression]], axis=0)
    names = list(model.identity_names[:n_identity]) + list(model.expression_names[:n_expression])
    if len(basis) == 0:
        raise AssetError("the merged basis is empty: ask for at least one component")
    return basis, names
