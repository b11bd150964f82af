"""Landmark schemes: flip permutations and the points that define the inter-ocular distance.

Data form: a permutation ``perm (L,)`` int, 0-based, such that after a horizontal flip of the
image the new point ``j`` is the mirrored old point ``perm[j]``. Every permutation here is an
involution (``perm[perm] == arange(L)``), so flipping twice is the identity.
"""
from __future__ import annotations

from typing import Dict, Tuple

import numpy as np

__all__ = ["FLIP_PERMUTATIONS", "OUTER_EYE_CORNERS", "SCHEME_SIZES", "flip_permutation",
           "scheme_for_size", "flip_landmarks"]


def _ibug68() -> np.ndarray:
    pairs = [(i, 16 - i) for i in range(8)]  # jaw 1<->17 ... 8<->10, 9 fixed
    pairs += [(17 + i, 26 - i) for i in range(5)]  # brows 18<->27 ... 22<->23
    pairs += [(31, 35), (32, 34)]  # nostrils 32<->36, 33<->35, 34 fixed
    pairs += [(36, 45), (37, 44), (38, 43), (39, 42), (40, 47), (41, 46)]  # eyes
    pairs += [(48, 54), (49, 53), (50, 52), (55, 59), (56, 58)]  # outer lips, 52 and 58 fixed
    pairs += [(60, 64), (61, 63), (65, 67)]  # inner lips, 63 and 67 fixed
    perm = np.arange(68)
    for a, b in pairs:
        perm[a], perm[b] = b, a
    return perm


_AFLW21_1BASED = [6, 5, 4, 3, 2, 1, 12, 11, 10, 9, 8, 7, 17, 16, 15, 14, 13, 20, 19, 18, 21]

#: scheme name -> 0-based flip permutation
FLIP_PERMUTATIONS: Dict[str, np.ndarray] = {
    "ibug68": _ibug68(),
    "aflw21": np.asarray(_AFLW21_1BASED) - 1,
}

#: scheme name -> 0-based indices of the two outer eye corners (the NME normaliser)
OUTER_EYE_CORNERS: Dict[str, Tuple[int, int]] = {
    "ibug68": (36, 45),  # 1-based 37 and 46
    "aflw21": (6, 11),  # LeftEyeLeftCorner, RightEyeRightCorner
}

SCHEME_SIZES = {name: len(p) for name, p in FLIP_PERMUTATIONS.items()}


def flip_permutation(scheme: str) -> np.ndarray:
    """The 0-based flip permutation of ``scheme`` ("ibug68" or "aflw21")."""
    if scheme not in FLIP_PERMUTATIONS:
        raise KeyError(f"unknown landmark scheme {scheme!r} (known: {', '.join(FLIP_PERMUTATIONS)})")
    return FLIP_PERMUTATIONS[scheme].copy()


def scheme_for_size(n_points: int) -> str:
    """The scheme with ``n_points`` landmarks."""
    for name, n in SCHEME_SIZES.items():
        if n == n_points:
            return name
    raise ValueError(f"no landmark scheme has {n_points} points "
                     f"(known: {', '.join(f'{k} ({v})' for k, v in SCHEME_SIZES.items())})")


def flip_landmarks(landmarks: np.ndarray, width: int, scheme: str) -> np.ndarray:
    """Landmarks of the horizontally flipped image.

    Args:
        landmarks: ``(..., L, 2)`` pixels (pixel centres at integers).
        width: image width W; x -> W - 1 - x.
        scheme: the landmark scheme, for the point permutation.

    Returns:
        ``(..., L, 2)``.
    """
    landmarks = np.asarray(landmarks, dtype=np.float64)
    perm = flip_permutation(scheme)
    if landmarks.shape[-2] != len(perm):
        raise ValueError(f"landmarks must be (..., {len(perm)}, 2) for {scheme}, "
                         f"got {landmarks.shape}")
    out = landmarks[..., perm, :].copy()
    out[..., 0] = (width - 1) - out[..., 0]
    return out
