"""The geometry-image model (HDF5 schema v1) as torch buffers.

Data form: ``mean (H, W, 3)`` mm, ``basis (D, H, W, 3)`` mm per unit alpha, ``faces (F, 3)``
long (grid vertex k = row * W + col), ``valid (H, W)`` uint8 (0 off the surface, 1 on the
source surface, 2 inside a closed hole), landmark sets ``uv (L, 2)`` + ``available (L,)``.
This module reads the file only; it never imports ``mmstn_assets``.
"""
from __future__ import annotations

import functools
import json
import os
import re
from typing import Dict, List, Optional, Tuple

import h5py
import numpy as np
import torch
from torch import nn

from mmstn_format.files import not_a_regular_file
from mmstn_format.ranges import length_problem, unit_square_problem, units_problem
from mmstn_format.safe_hdf5 import CHECKSUM_ATTR, datasets_sha256, probe_readable, unsafe_object
from mmstn_format.schema import MODEL_FORMAT, MODEL_FORMAT_VERSION
from mmstn_runtime.core.contour import JawCurves, contour_tensors, read_contour_group

__all__ = ["ModelFormatError", "GeometryImageModel", "FORMAT_NAME", "FORMAT_MAJOR", "JAW_CONVENTIONS",
           "check_jaw"]

#: how the jaw points of a set with contour curves are placed (docs/conventions.md, "Jaw"):
#: ``contour`` = the visible silhouette (300-W's annotation; the marching contour, pose
#: dependent), ``3d`` = fixed surface points, the frontal contour's nodes, projected whether
#: visible or not (AFLW2000-3D's and 300W-LP's ``pt3d``)
JAW_CONVENTIONS = ("contour", "3d")


def check_jaw(jaw: str) -> str:
    if jaw not in JAW_CONVENTIONS:
        raise ValueError(f"jaw must be one of {', '.join(JAW_CONVENTIONS)}, got {jaw!r}")
    return jaw

FORMAT_NAME = MODEL_FORMAT  # the file format both sides share (mmstn_format.schema)
FORMAT_MAJOR = MODEL_FORMAT_VERSION


class ModelFormatError(ValueError):
    """A model file that is not a readable mmstn geometry image of schema v1."""


def _attr_str(value) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray) and value.shape == ():
        return _attr_str(value[()])
    return str(value)


def _major(value) -> Optional[int]:
    try:
        if isinstance(value, (bytes, str, np.bytes_, np.str_)):
            return int(_attr_str(value).strip().split(".")[0])
        return int(np.asarray(value).reshape(()))
    except (TypeError, ValueError):
        return None


def _strings(ds) -> List[str]:
    return [s.decode("utf-8") if isinstance(s, bytes) else str(s) for s in ds[()].tolist()]


def _open_model_file(path: str) -> h5py.File:
    """The open HDF5 file of a schema-v1 model, checked before any dataset is read: a regular
    file (a FIFO would block the reader), readable to the end in a child process (a damaged file
    can make libhdf5 spin forever or crash, which must end in one line, not a hung command), no
    external storage or links, the format, its major version, lengths in mm, and the datasets'
    checksum when stored.

    Raises:
        ModelFormatError: the one-line message names the file."""
    not_regular = not_a_regular_file(path)
    if not_regular is not None:  # never opened
        raise ModelFormatError(f"{path}: " + ("no such model file" if not_regular == "no such file"
                                              else not_regular))
    problem = probe_readable(path)
    if problem is not None:
        raise ModelFormatError(f"{path}: " + ("not an HDF5 file" if problem.startswith(
            "not an HDF5 file") else problem))
    try:
        f = h5py.File(path, "r")
    except OSError:
        raise ModelFormatError(f"{path}: not an HDF5 file") from None
    try:
        unsafe = unsafe_object(f)
        if unsafe:
            raise ModelFormatError(f"{path}: {unsafe}")
        fmt = _attr_str(f.attrs["format"]) if "format" in f.attrs else None
        if fmt != FORMAT_NAME:
            raise ModelFormatError(
                f"{path}: format is {fmt!r}, expected {FORMAT_NAME!r}")
        major = _major(f.attrs.get("format_version"))
        if major != FORMAT_MAJOR:
            raise ModelFormatError(
                f"{path}: format_version {_attr_str(f.attrs.get('format_version'))} "
                f"is not supported, expected {FORMAT_MAJOR}")
        # every length is read as mm (the STN's scale, the value ranges, the fit's prior):
        # a model in another unit would load and fit wrongly without a word
        problem = units_problem(f.attrs)
        if problem:
            raise ModelFormatError(f"{path}: {problem}")
        if CHECKSUM_ATTR in f.attrs and _attr_str(f.attrs[CHECKSUM_ATTR]) != datasets_sha256(f):
            raise ModelFormatError(f"{path}: the datasets do not match the stored "
                                   f"{CHECKSUM_ATTR} (the file is corrupt or was changed "
                                   "after it was written)")
    except BaseException:
        f.close()
        raise
    return f


def _dataset(f: h5py.File, path: str, key: str, ndim: int, last: Optional[int] = None) -> np.ndarray:
    """Dataset ``key`` with ``ndim`` dimensions (the last of size ``last``), read whole."""
    if key not in f or not isinstance(f[key], h5py.Dataset):
        raise ModelFormatError(f"{path}: dataset {key!r} is missing")
    a = f[key][()]
    if a.ndim != ndim or (last is not None and a.shape[-1] != last):
        raise ModelFormatError(
            f"{path}: dataset {key!r} has shape {a.shape}, expected {ndim} dims"
            + (f" ending in {last}" if last is not None else ""))
    return a


def _read_geometry(f: h5py.File, path: str):
    """``(mean (H, W, 3) mm, basis (D, H, W, 3) mm, faces (F, 3), valid (H, W), basis_names or
    None)`` of a model file, their shapes, dtypes and value ranges checked."""
    mean = _dataset(f, path, "mean", 3, 3)
    basis = _dataset(f, path, "basis", 4, 3)
    faces = _dataset(f, path, "faces", 2, 3)
    for key, values in (("mean", mean), ("basis", basis)):
        if not np.issubdtype(values.dtype, np.number):
            raise ModelFormatError(f"{path}: dataset {key!r} has dtype {values.dtype}, "
                                   "expected numbers")
        # finite, and |value| <= mmstn_format.ranges.MAX_ABS_MM (a finite 3e38 broke
        # training at its first step)
        problem = length_problem(f"dataset {key!r}", values)
        if problem:
            raise ModelFormatError(f"{path}: {problem}")
    H, W = mean.shape[:2]
    if basis.shape[1:] != mean.shape:
        raise ModelFormatError(f"{path}: basis has shape {basis.shape}, expected "
                               f"(D, {H}, {W}, 3)")
    valid = _dataset(f, path, "valid", 2) if "valid" in f else np.ones((H, W), np.uint8)
    if valid.shape != (H, W):
        raise ModelFormatError(f"{path}: valid has shape {valid.shape}, expected {(H, W)}")
    basis_names = _strings(f["basis_names"]) if "basis_names" in f else None
    if basis_names is not None and len(basis_names) != basis.shape[0]:
        raise ModelFormatError(f"{path}: basis_names has {len(basis_names)} entries, "
                               f"expected {basis.shape[0]}")
    return mean, basis, faces, valid, basis_names


def _read_landmark_sets(f: h5py.File, path: str):
    """``(landmarks, contours)`` of a model file's ``landmarks/`` groups: per set ``(uv (L, 2)
    in [0, 1] or NaN, available (L,) bool, names or None)`` and its jaw curves when stored."""
    landmarks, contours = {}, {}
    if "landmarks" not in f:
        return landmarks, contours
    for set_name, g in f["landmarks"].items():
        if "uv" not in g:
            raise ModelFormatError(f"{path}: landmarks/{set_name}/uv is missing")
        uv = np.asarray(g["uv"][()], dtype=np.float64)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise ModelFormatError(f"{path}: landmarks/{set_name}/uv has shape "
                                   f"{uv.shape}, expected (L, 2)")
        problem = unit_square_problem(f"landmarks/{set_name}/uv", uv)
        if problem:  # NaN marks an undefined point (made unavailable by the model)
            raise ModelFormatError(f"{path}: {problem}")
        avail = (np.asarray(g["available"][()]) if "available" in g
                 else np.ones(len(uv), np.uint8))
        names = _strings(g["names"]) if "names" in g else None
        if avail.shape != (len(uv),) or (names is not None and len(names) != len(uv)):
            raise ModelFormatError(f"{path}: landmarks/{set_name} has inconsistent "
                                   f"lengths (uv {len(uv)})")
        landmarks[set_name] = (torch.from_numpy(uv), torch.from_numpy(avail != 0), names)
        if "contour" in g:
            try:
                contours[set_name] = read_contour_group(g["contour"])
            except ValueError as e:
                raise ModelFormatError(f"{path}: landmarks/{set_name}/{e}") from None
    return landmarks, contours


@functools.lru_cache(maxsize=256)
def _buffer_name(set_name: str, what: str) -> str:
    return "landmarks_" + re.sub(r"\W", "_", set_name) + "_" + what


class GeometryImageModel(nn.Module):
    """A linear face model sampled on an H x W grid.

    Buffers (follow ``.to()``): ``mean (H, W, 3)``, ``basis (D, H, W, 3)``, ``faces (F, 3)``
    long, ``valid (H, W)`` uint8 and, per landmark set, its ``uv (L, 2)`` and
    ``available (L,)`` bool. With ``trainable_basis=True`` mean and basis are parameters.
    ``contours``: optional jaw curves per landmark set (the arrays of
    ``landmarks/<set>/contour``; :mod:`mmstn_runtime.core.contour`), see :meth:`contour`.
    """

    def __init__(self, mean: torch.Tensor, basis: torch.Tensor, faces: torch.Tensor,
                 valid: Optional[torch.Tensor] = None, basis_names: Optional[List[str]] = None,
                 landmarks: Optional[Dict[str, Tuple[torch.Tensor, torch.Tensor, List[str]]]] = None,
                 attrs: Optional[dict] = None, trainable_basis: bool = False,
                 contours: Optional[Dict[str, Dict[str, np.ndarray]]] = None):
        super().__init__()
        if mean.ndim != 3 or mean.shape[-1] != 3:
            raise ValueError(f"mean must be (H, W, 3), got {tuple(mean.shape)}")
        H, W, _ = mean.shape
        if H < 2 or W < 2:
            raise ValueError(f"mean must be (H, W, 3) with H, W >= 2, got {tuple(mean.shape)}")
        if basis.ndim != 4 or basis.shape[1:] != mean.shape:
            raise ValueError(f"basis must be (D, {H}, {W}, 3), got {tuple(basis.shape)}")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"faces must be (F, 3), got {tuple(faces.shape)}")
        if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= H * W):
            raise ValueError(f"faces must index grid vertices 0..{H * W - 1}, "
                             f"got range {int(faces.min())}..{int(faces.max())}")
        if valid is None:
            valid = torch.ones(H, W, dtype=torch.uint8)
        if valid.shape != (H, W):
            raise ValueError(f"valid must be ({H}, {W}), got {tuple(valid.shape)}")
        if trainable_basis:
            self.mean = nn.Parameter(mean.clone())
            self.basis = nn.Parameter(basis.clone())
        else:
            self.register_buffer("mean", mean)
            self.register_buffer("basis", basis)
        self.register_buffer("faces", faces.long())
        self.register_buffer("valid", valid.to(torch.uint8))
        D = basis.shape[0]
        self._basis_names = list(basis_names) if basis_names is not None else [
            f"b{d:02d}" for d in range(D)]
        if len(self._basis_names) != D:
            raise ValueError(f"basis_names must have {D} entries, got {len(self._basis_names)}")
        self._landmark_sets: Dict[str, List[str]] = {}
        for name, (uv, available, names) in (landmarks or {}).items():
            if uv.ndim != 2 or uv.shape[1] != 2:
                raise ValueError(f"landmark set {name!r}: uv must be (L, 2), got {tuple(uv.shape)}")
            if available.shape != uv.shape[:1]:
                raise ValueError(f"landmark set {name!r}: available must be ({uv.shape[0]},), "
                                 f"got {tuple(available.shape)}")
            finite = torch.isfinite(uv).all(-1)
            avail = available.bool() & finite
            # undefined points get a harmless position; they stay marked unavailable
            uv = torch.where(finite[:, None], uv, torch.full_like(uv, 0.5)).clamp(0, 1)
            self.register_buffer(_buffer_name(name, "uv"), uv.to(mean.dtype))
            self.register_buffer(_buffer_name(name, "available"), avail)
            self._landmark_sets[name] = list(names) if names is not None else [
                str(i) for i in range(uv.shape[0])]
        self._contour_sets: List[str] = []
        for name, arrays in (contours or {}).items():
            if name not in self._landmark_sets:
                raise ValueError(f"contour of landmark set {name!r}, which the model does not have")
            tensors = contour_tensors(arrays, H, W, len(self._landmark_sets[name]))
            for key, value in tensors.items():
                self.register_buffer(_buffer_name(name, "contour_" + key),
                                     value.to(mean.dtype) if value.is_floating_point() else value)
            self._contour_sets.append(name)
        self.attrs = dict(attrs or {})

    # ------------------------------------------------------------------ reading
    @classmethod
    def from_file(cls, path, device=None, dtype: torch.dtype = torch.float32,
                  trainable_basis: bool = False) -> "GeometryImageModel":
        """Read a schema-v1 model file.

        Raises:
            ModelFormatError: not HDF5, another format, an unsupported major version, or a
                missing/misshapen dataset; the one-line message names the file.
        """
        path = os.fspath(path)
        name = os.path.basename(path)
        with _open_model_file(path) as f:
            mean, basis, faces, valid, basis_names = _read_geometry(f, path)
            landmarks, contours = _read_landmark_sets(f, path)
            attrs = {k: (_attr_str(v) if isinstance(v, (bytes, str)) else
                         (v.item() if isinstance(v, np.generic) else v))
                     for k, v in f.attrs.items()}
        try:
            model = cls(torch.from_numpy(np.asarray(mean, np.float64)),
                        torch.from_numpy(np.asarray(basis, np.float64)),
                        torch.from_numpy(np.asarray(faces, np.int64)),
                        torch.from_numpy(np.asarray(valid, np.uint8)),
                        basis_names, landmarks, attrs, trainable_basis, contours)
        except ValueError as e:
            raise ModelFormatError(f"{path}: {e}") from None
        model.path = path
        model.file_name = name
        return model.to(device=device, dtype=dtype)

    # ------------------------------------------------------------------ properties
    @property
    def height(self) -> int:
        return int(self.mean.shape[0])

    @property
    def width(self) -> int:
        return int(self.mean.shape[1])

    @property
    def n_basis(self) -> int:
        """D, the number of shape components."""
        return int(self.basis.shape[0])

    @property
    def n_params(self) -> int:
        """6 + D: the width of theta = (r (3), t (2), log s (1), alpha (D))."""
        return 6 + self.n_basis

    @property
    def basis_names(self) -> List[str]:
        return list(self._basis_names)

    @property
    def landmark_sets(self) -> List[str]:
        return list(self._landmark_sets)

    @property
    def provenance(self) -> dict:
        try:
            return json.loads(self.attrs.get("provenance", "{}"))
        except (TypeError, ValueError):
            return {}

    def landmark_names(self, name: str) -> List[str]:
        self._check_set(name)
        return list(self._landmark_sets[name])

    def _check_set(self, name: str) -> None:
        if name not in self._landmark_sets:
            have = ", ".join(self._landmark_sets) or "none"
            raise KeyError(f"landmark set {name!r} is not in the model (it has: {have})")

    def landmarks(self, name: str, jaw: Optional[str] = None) -> Tuple[torch.Tensor, torch.Tensor]:
        """Landmark set ``name``: ``(uv (L, 2), available (L,) bool)``.

        ``jaw="3d"`` (a set with contour curves): the curves' points at their frontal nodes
        (the contour of the mean at the frontal pose, ``contour/frontal`` in the file), marked
        available: fixed surface points, the 3D-landmark convention. Otherwise (None,
        "contour") the file's fixed points, the jaw unavailable (it follows the pose,
        :meth:`contour`).
        """
        self._check_set(name)
        uv = getattr(self, _buffer_name(name, "uv"))
        avail = getattr(self, _buffer_name(name, "available"))
        if jaw is None or check_jaw(jaw) == "contour":
            return uv, avail
        curves = self.contour(name)
        if curves is None:
            return uv, avail
        node = curves.frontal.to(uv.device)
        W, H = self.width, self.height
        frontal_uv = torch.stack([(node % W).to(uv.dtype) / (W - 1), (node // W).to(uv.dtype) / (H - 1)], 1)
        point = curves.point.to(uv.device)
        return uv.index_copy(0, point, frontal_uv), avail.clone().index_fill_(0, point, True)

    def contour(self, name: str) -> Optional[JawCurves]:
        """The jaw curves of landmark set ``name``, or None when the file has none (the jaw
        points are then unavailable, as ``landmarks(name)`` says)."""
        self._check_set(name)
        if name not in self._contour_sets:
            return None
        return JawCurves(*(getattr(self, _buffer_name(name, "contour_" + k)) for k in JawCurves._fields))

    def available(self, name: str, contour: bool = True) -> torch.Tensor:
        """``(L,)`` bool: the fixed points of set ``name`` and, with ``contour`` and curves in
        the model, the contour points."""
        avail = self.landmarks(name)[1]
        curves = self.contour(name) if contour else None
        if curves is None:
            return avail
        return avail.clone().index_fill_(0, curves.point, True)

    def stacked_basis(self) -> torch.Tensor:
        """``(3 (D + 1) + 1, H W)``: mean, basis and a ones row stacked (the STN's fast path,
        :func:`~mmstn_runtime.core.grid.stack_basis`).

        Cached while mean and basis are unchanged buffers; rebuilt (and differentiable) on
        every call when they are trainable parameters that require grad.
        """
        from mmstn_runtime.core.grid import stack_basis
        mean, basis = self.mean, self.basis
        if mean.requires_grad or basis.requires_grad:
            return stack_basis(mean, basis)
        key = (mean.data_ptr(), mean._version, basis.data_ptr(), basis._version,
               mean.dtype, str(mean.device))
        cached = getattr(self, "_stacked_cache", None)
        if cached is None or cached[0] != key:
            # never cache an inference tensor: one built under torch.inference_mode() could not
            # be saved for backward by a later training step
            with torch.inference_mode(False), torch.no_grad():
                cached = (key, stack_basis(mean, basis), mean, basis)
            self._stacked_cache = cached
        return cached[1]

    def width_mm(self) -> float:
        """Extent of the valid mean along x, in mm (used to pick a default scale)."""
        m = self.valid > 0
        x = self.mean[..., 0][m]
        return float(x.max() - x.min()) if x.numel() else 1.0

    def extra_repr(self) -> str:
        return (f"height={self.height}, width={self.width}, n_basis={self.n_basis}, "
                f"landmark_sets={self.landmark_sets}")
