"""The in-memory linear face model that every source reader returns.

A ``LinearFaceModel`` holds a triangle mesh in millimetres and its linear bases:

- ``vertices (N, 3) float64`` mean shape, mm, model frame of DESIGN.md (+x subject's left,
  +y up, +z towards the camera) up to a rigid motion that ``symmetry`` removes;
- ``faces (M, 3) int64`` triangles;
- ``identity (K, N, 3) float64`` identity components *scaled by their standard deviation*
  (mm per unit alpha, alpha ~ N(0, I));
- ``expression (E, N, 3) float64`` expression components, same scaling convention;
- ``landmarks``: set name -> (names (L,), vertex index (L,) int64 with -1 where undefined);
- ``contours`` (optional): eos's face-outline vertex lists ``{"right", "left"}`` for the iBUG
  jaw curves (``mmstn_assets.contour``).
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np

from .errors import AssetError


@dataclasses.dataclass
class LinearFaceModel:
    vertices: np.ndarray
    faces: np.ndarray
    identity: np.ndarray
    expression: np.ndarray
    identity_names: list[str]
    expression_names: list[str]
    landmarks: dict[str, tuple[list[str], np.ndarray]]
    source: str
    inputs: list[dict]  # [{"path": str, "sha256": str}]
    parameters: dict = dataclasses.field(default_factory=dict)
    #: optional partial mirror map from the source (index -> mirror index, -1 unknown)
    mirror_hint: np.ndarray | None = None
    #: optional eos contour candidates: {"right": (n,) int64, "left": (n,) int64} vertex indices
    contours: dict | None = None

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    def validate(self, path=None) -> "LinearFaceModel":
        """Check shapes, finiteness and index ranges; raise AssetError naming ``path``."""
        n = self.vertices.shape[0]
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise AssetError(f"vertices must be (N, 3), got {self.vertices.shape}", path)
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            raise AssetError(f"faces must be (M, 3), got {self.faces.shape}", path)
        if self.faces.min() < 0 or self.faces.max() >= n:
            raise AssetError(f"face indices must lie in [0, {n}), got [{self.faces.min()}, {self.faces.max()}]", path)
        for label, basis in (("identity", self.identity), ("expression", self.expression)):
            if basis.ndim != 3 or basis.shape[1:] != (n, 3):
                raise AssetError(f"{label} basis must be (K, {n}, 3) for a {n}-vertex mesh, got {basis.shape}", path)
            if not np.isfinite(basis).all():
                bad = int(np.argwhere(~np.isfinite(basis))[0, 0])
                raise AssetError(f"{label} basis has NaN/Inf values (component {bad})", path)
        if not np.isfinite(self.vertices).all():
            raise AssetError("mean shape has NaN/Inf values", path)
        return self


def sha256_of(path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def input_record(path) -> dict:
    path = Path(path)
    return {"path": str(path), "name": path.name, "sha256": sha256_of(path)}


def require_file(path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise AssetError("file not found", path)
    return path
