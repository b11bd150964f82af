"""The 3DMM spatial transformer: localiser -> theta -> grid generator -> sampler -> mask.

Data form: ``images (B, C, H, W)`` float, ``theta (B, 6 + D)``; outputs on the model grid
``(B, C, H', W')`` with H' x W' the model's geometry-image size.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np
import torch
from torch import nn

import torch.nn.functional as F

from mmstn_runtime.core.contour import choose_positions_np, curve_columns, with_contour
from mmstn_runtime.core.eager import plain_eager
from mmstn_runtime.core.geometry import landmark_weights
from mmstn_runtime.core.model import check_jaw
from mmstn_runtime.core.grid import (check_theta, project_rows, projection_rows, projection_rows_np,
                                     scale_rows, scale_rows_np, theta_to_points)
from mmstn_runtime._threads import intra_op_threads
from mmstn_runtime.core.visibility import VISIBILITY_MODES, sampling_mask, visibility_mask

__all__ = ["STNOutput", "MorphableSTN", "check_images", "numpy_path"]


class StencilArrays(NamedTuple):
    """What the no-grad path (:func:`numpy_path`) gathers from the grid's coordinate planes,
    NumPy: ``gather`` the flat grid indices to take, in this order: each landmark's four
    corners (``4 L``), then with the contour every curve node (``K C``) and their neighbours on
    the left, right, above and below (``4 K C``: four blocks of ``K C``); ``weight (L, 4)`` the corners' bilinear
    weights (float64); with the contour ``point (K,)`` the landmarks of the curves and
    ``outward (K, 3)`` (float64), else None."""
    gather: np.ndarray
    weight: np.ndarray
    point: Optional[np.ndarray]
    outward: Optional[np.ndarray]


class LandmarkStencil(NamedTuple):
    """The model's part of the landmarks, independent of theta (:meth:`MorphableSTN._landmark_stencil`):
    ``columns (Q, 4 L)`` the stacked columns of each landmark's four grid corners,
    ``weight (L, 4)`` their bilinear weights, ``curves`` the jaw curves (None: fixed jaw
    points), ``curve_columns (Q, 3 K C)`` or None."""
    columns: torch.Tensor
    weight: torch.Tensor
    curves: Optional[object]
    curve_columns: Optional[torch.Tensor]


def numpy_path(theta: torch.Tensor, stacked: torch.Tensor) -> bool:
    """Whether :class:`MorphableSTN` computes its small per-call arithmetic (the projection
    rows, the landmarks' corners, the contour choice) in NumPy float64: on the CPU, when no
    gradient to theta or to the model is recorded (by autograd, forward-mode AD or a torch.func
    transform), outside a trace, script or compile. There
    a few hundred small torch ops cost their dispatch, not their arithmetic (issue 17); the
    large ones (the grid product, the mask, the sample) stay torch. Otherwise the torch path
    (differentiable, any device)."""
    if theta.device.type != "cpu" or stacked.device.type != "cpu":
        return False
    if torch.is_grad_enabled() and (theta.requires_grad or stacked.requires_grad):
        return False
    return plain_eager(theta)  # vmap / grad / jvp of torch.func, forward-mode AD: torch ops


class STNOutput:
    """What :class:`MorphableSTN` returns; unpacks and indexes like the tuple of its fields.

    Fields: ``texture (B, C, H', W')`` = sampled x mask; ``sampled (B, C, H', W')`` unmasked;
    ``mask (B, 1, H', W')`` in {0, 1}, no gradient; ``points (B, H', W', 2)`` pixels;
    ``landmarks (B, L, 2)`` pixels (all L points of the set; see ``available``; jaw points
    follow the pose along their contour curves when the model has them, core/contour.py);
    ``theta (B, 6 + D)``. ``sampled`` and ``points`` are computed (with their gradients) on
    first access: the head's forward and backward pass need neither.
    """

    _fields = ("texture", "sampled", "mask", "points", "landmarks", "theta")
    __slots__ = ("texture", "mask", "landmarks", "theta", "_sampled", "_points", "_make")

    def __init__(self, texture, mask, landmarks, theta, make_sampled, make_points):
        self.texture, self.mask, self.landmarks, self.theta = texture, mask, landmarks, theta
        self._sampled = self._points = None
        self._make = (make_sampled, make_points)

    @property
    def sampled(self) -> torch.Tensor:
        if self._sampled is None:
            self._sampled = self._make[0]()
        return self._sampled

    @property
    def points(self) -> torch.Tensor:
        if self._points is None:
            self._points = self._make[1]()
        return self._points

    def __iter__(self):
        return (getattr(self, f) for f in self._fields)

    def __len__(self) -> int:
        return len(self._fields)

    def __getitem__(self, i):
        return tuple(self)[i]


def check_images(images) -> None:
    """Raise unless ``images`` is a float ``(B, C, H, W)`` tensor with H, W >= 2."""
    if not isinstance(images, torch.Tensor):
        raise TypeError(f"images must be a torch.Tensor (B, C, H, W), got {type(images).__name__}")
    if images.ndim != 4:
        raise ValueError(f"images must be (B, C, H, W), got {tuple(images.shape)}")
    if not images.is_floating_point():
        raise ValueError(f"images must be a float tensor, got {images.dtype}")
    if images.shape[-1] < 2 or images.shape[-2] < 2:
        raise ValueError(f"images must be at least 2 x 2 pixels, got {tuple(images.shape)}")


class MorphableSTN(nn.Module):
    """3D morphable model as a spatial transformer.

    Args:
        model: a :class:`~mmstn_runtime.core.model.GeometryImageModel`.
        localiser: a module mapping images ``(B, C, H, W)`` to ``theta (B, 6 + D)``; may be None
            when ``forward`` is always given theta.
        landmark_set: the model's landmark set used for ``STNOutput.landmarks``.
        visibility: "normals" (the paper's back-face test), "zbuffer" (self-occlusion as well)
            or "none".
        jaw: "contour" (the jaw points follow the visible silhouette along the model's curves,
            as 300-W annotates) or "3d" (fixed surface points, the frontal contour's nodes, as
            AFLW2000-3D annotates); see :data:`~mmstn_runtime.core.model.JAW_CONVENTIONS`.
    """

    def __init__(self, model, localiser: Optional[nn.Module] = None,
                 landmark_set: Optional[str] = "ibug68", visibility: str = "normals",
                 jaw: str = "contour"):
        super().__init__()
        check_jaw(jaw)
        if visibility not in VISIBILITY_MODES:
            raise ValueError(f"visibility must be one of {', '.join(VISIBILITY_MODES)}, "
                             f"got {visibility!r}")
        if landmark_set is not None:
            model.landmarks(landmark_set)  # raises KeyError naming the sets it has
        self.model = model
        self.localiser = localiser
        self.landmark_set = landmark_set
        self.visibility = visibility
        self.jaw = jaw

    @property
    def landmark_available(self) -> torch.Tensor:
        """``(L,)`` bool: which landmarks the model defines (the jaw when it has contour curves)."""
        return self.model.available(self.landmark_set)

    def forward(self, images: torch.Tensor, theta: Optional[torch.Tensor] = None,
                image_mask: Optional[torch.Tensor] = None) -> STNOutput:
        """The texture, mask and landmarks of ``images (B, C, H, W)`` at ``theta`` (the
        localiser's when None). ``image_mask (B, 1, H, W)``: 1 where a pixel is image content,
        0 where it is not (the black padding of a crop that reaches past the photo's border);
        texels whose sample blends with a 0 pixel are masked out. None = every pixel."""
        check_images(images)
        if image_mask is not None and (image_mask.dim() != 4 or image_mask.shape[1] != 1
                                       or image_mask.shape[0] != images.shape[0]
                                       or image_mask.shape[-2:] != images.shape[-2:]):
            raise ValueError(f"image_mask must be ({images.shape[0]}, 1, {images.shape[-2]}, "
                             f"{images.shape[-1]}), got {tuple(image_mask.shape)}")
        if theta is None:
            if self.localiser is None:
                raise ValueError("MorphableSTN has no localiser: pass theta (B, 6 + D)")
            theta = self.localiser(images)
        check_theta(theta, self.model.n_basis)
        if theta.shape[0] != images.shape[0]:
            raise ValueError(f"theta must be ({images.shape[0]}, {self.model.n_params}), "
                             f"got {tuple(theta.shape)}")
        m = self.model
        dt = m.mean.dtype
        theta = theta.to(dt)
        Hm, Wm = m.height, m.width
        H, W = images.shape[-2:]
        B = theta.shape[0]
        stacked = m.stacked_basis()
        images = images.to(dt)
        # grid_sample's coordinates straight from the product: x_n = 2 x / (W - 1) - 1
        factor = (2.0 / (W - 1), 2.0 / (H - 1))
        rows_np = None
        if numpy_path(theta, stacked):  # the same rows in NumPy float64 (a few ops, not 80)
            rows_np = projection_rows_np(theta.detach().numpy())  # (B, 2, Q) px
            rows = torch.from_numpy(rows_np).to(dt)
            scaled = torch.from_numpy(scale_rows_np(rows_np, np.array(factor), -np.ones(2))).to(dt)
        else:
            rows = projection_rows(theta)  # (B, 2, Q) px: built once, used by grid and landmarks
            f = torch.tensor(factor, dtype=dt, device=theta.device)
            scaled = scale_rows(rows, f, -torch.ones_like(f))
        planes = project_rows(scaled, stacked).view(B, 2, Hm, Wm)
        grid = planes.permute(0, 2, 3, 1)  # (B, H', W', 2), as theta_to_points2d(theta, ..., factor, offset)
        lms = None
        if rows_np is not None and self.landmark_set is not None:  # before the mask hides samples
            lms = torch.from_numpy(self._landmarks_np(planes.numpy().reshape(B, 2, Hm * Wm), factor,
                                                      rows_np)).to(dt)
        # the mask (B, 1, H', W'), no gradient; masked-out vertices sample far outside the
        # image, where grid_sample (zeros padding) returns 0 with zero gradient to image and
        # grid: texture = sampled * mask exactly, without a multiply forward and backward.
        # In place on the product's output, which autograd does not keep (mm saves its inputs).
        mask = self._mask(theta, planes, image_mask, hide=-4.0)
        texture = F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros",
                                align_corners=True)  # (B, C, H', W')

        def make_sampled():  # the grid again (the texture's was masked in place), same ops
            g = project_rows(scaled, stacked).view(B, 2, Hm, Wm).permute(0, 2, 3, 1)
            return F.grid_sample(images, g, mode="bilinear", padding_mode="zeros",
                                 align_corners=True)

        def make_points():  # (B, H', W', 2) px
            return project_rows(rows, stacked).view(B, 2, Hm, Wm).permute(0, 2, 3, 1)

        if self.landmark_set is None:
            lms = theta.new_zeros(theta.shape[0], 0, 2)
        elif lms is None:
            # (B, 2, 4 L) corners and (B, K, C) contour scores: small ops, where each parallel
            # region can wait a scheduler slice for its second thread on a busy machine (_threads)
            with intra_op_threads(1, theta.device):
                lms = self._landmarks(theta, rows, stacked)
        return STNOutput(texture, mask, lms, theta, make_sampled, make_points)

    def landmarks(self, theta: torch.Tensor) -> torch.Tensor:
        """``(B, L, 2)`` px: :attr:`STNOutput.landmarks` of ``theta (B, 6 + D)`` alone (the same
        function, differentiable), without the grid, mask and texture: what the landmark and
        prior terms of training need."""
        if self.landmark_set is None:
            raise ValueError("MorphableSTN has no landmark set")
        check_theta(theta, self.model.n_basis)
        theta = theta.to(self.model.mean.dtype)
        with intra_op_threads(1, theta.device):
            return self._landmarks(theta, projection_rows(theta), self.model.stacked_basis())

    def _landmarks(self, theta: torch.Tensor, rows: torch.Tensor, stacked: torch.Tensor) -> torch.Tensor:
        """``(B, L, 2)`` px: the landmark set bilinearly on the grid, the jaw along its contour."""
        prep = self._landmark_stencil(stacked)
        corners = project_rows(rows, prep.columns)  # (B, 2, 4 L)
        lms = (corners.view(-1, 2, *prep.weight.shape) * prep.weight).sum(-1).transpose(1, 2)  # (B, L, 2)
        if self.jaw == "contour":
            lms = with_contour(lms, theta, stacked, prep.curves, prep.curve_columns, rows)
        return lms

    def _landmarks_np(self, planes: np.ndarray, factor, rows: np.ndarray) -> np.ndarray:
        """:meth:`_landmarks` on the no-grad path: ``(B, L, 2)`` px (float64), gathered from the
        grid's normalised coordinate planes ``planes (B, 2, H' W')`` (``x_n = x factor - 1``,
        before the mask hides any) instead of projected again: the corners weighted, the
        contour chosen as :func:`~mmstn_runtime.core.contour.select_positions_with` chooses
        (visible: the cross product of the central differences, whose sign the positive
        factors keep, is > 0; then the largest projection on the curve's outward direction,
        in px). ``rows (B, 2, Q)`` px: the outward directions' projection."""
        a = self._stencil_arrays()
        B = planes.shape[0]
        L = a.weight.shape[0]
        # one take from the (2 B, H' W') planes (NumPy's take along the last axis of a 2-D
        # array: 13 us for 8,448 nodes, where indexing a 3-D array's last axis took 98)
        n = len(a.gather)
        taken = np.take(planes.reshape(2 * B, planes.shape[2]), a.gather, axis=1).astype(np.float64).reshape(B, 2, n)
        to_px = 1.0 / np.asarray(factor, np.float64)[:, None]  # (2, 1)
        lms = (taken[:, :, :4 * L].reshape(B, 2, L, 4) * a.weight).sum(-1)
        lms = ((lms + 1.0) * to_px).transpose(0, 2, 1)  # (B, L, 2) px
        if a.point is None:
            return lms
        K = len(a.point)
        KC = (n - 4 * L) // 5
        centre = ((taken[:, :, 4 * L:4 * L + KC] + 1.0) * to_px).reshape(B, 2, K, KC // K)
        left, right, up, down = taken[:, :, 4 * L + KC:].reshape(B, 2, 4, K, KC // K).transpose(2, 0, 1, 3, 4)
        direction = rows[:, :, :3] @ a.outward.T  # (B, 2, K): M o_k
        best = choose_positions_np(centre, right - left, down - up, direction)  # (B, K)
        chosen = np.take_along_axis(centre, best[:, None, :, None], 3)[..., 0]  # (B, 2, K)
        lms[:, a.point] = chosen.transpose(0, 2, 1)
        return lms

    def _stencil_source(self):
        """The landmark set's bilinear stencil on the grid and its jaw curves, as both paths
        gather them: ``(index (L, 4) flat grid indices, weight (L, 4), curves or None)``."""
        m = self.model
        uv, _ = m.landmarks(self.landmark_set, self.jaw)
        index, weight = landmark_weights(uv, m.height, m.width)
        return index, weight, m.contour(self.landmark_set) if self.jaw == "contour" else None

    def _stencil_arrays(self) -> StencilArrays:
        """The no-grad path's :class:`StencilArrays`, built on its first use and kept while the
        model's landmark and curve tensors are unchanged (indices and weights only: a new mean
        or basis does not change them)."""
        m = self.model
        # keyed on the model's own buffers (the set's uv and its curves): landmarks(set, "3d")
        # builds a new uv tensor on every call
        raw = (m.landmarks(self.landmark_set)[0],) + tuple(m.contour(self.landmark_set) or ())
        key = (self.landmark_set, self.jaw, m.height, m.width) + tuple(
            (t.data_ptr(), t._version) for t in raw)
        cached = getattr(self, "_arrays_cache", None)
        if cached is not None and cached[0] == key:
            return cached[1]
        index, weight, curves = self._stencil_source()
        if curves is not None and len(curves.point) == 0:
            curves = None
        corners = index.reshape(-1).cpu().numpy()
        weight = weight.detach().cpu().numpy().astype(np.float64)
        if curves is None:
            arrays = StencilArrays(corners, weight, None, None)
        else:
            arrays = StencilArrays(
                np.concatenate([corners, curves.nodes.reshape(-1).cpu().numpy(),
                                curves.neighbours.reshape(-1, 4).T.reshape(-1).cpu().numpy()]),
                weight, curves.point.cpu().numpy(), curves.outward.detach().cpu().numpy().astype(np.float64))
        self._arrays_cache = (key, arrays)
        return arrays

    def _landmark_stencil(self, stacked: torch.Tensor) -> "LandmarkStencil":
        """What the landmarks need of the model and does not depend on theta, gathered once
        per ``stacked`` (rebuilt when the model's mean or basis change, or every call when they
        are trainable and ``stacked`` carries a gradient): the bilinear stencil's columns and
        weights and the contour curves' columns (:func:`~mmstn_runtime.core.contour.curve_columns`)."""
        key = (stacked.data_ptr(), stacked._version, stacked.dtype, str(stacked.device),
               tuple(stacked.shape), self.landmark_set, self.jaw)
        cached = getattr(self, "_stencil_cache", None)
        if cached is not None and cached[0] == key and not stacked.requires_grad:
            return cached[1]
        index, weight, curves = self._stencil_source()
        # never an inference tensor in the cache (a later training step could not save it)
        with torch.inference_mode(False):
            stencil = LandmarkStencil(
                stacked.index_select(1, index.reshape(-1)), weight.to(stacked.dtype), curves,
                None if curves is None else curve_columns(stacked, curves))
        if not stacked.requires_grad:
            self._stencil_cache = (key, stencil)
        return stencil

    @torch.no_grad()
    def _mask(self, theta: torch.Tensor, planes: torch.Tensor,
              image_mask: Optional[torch.Tensor] = None,
              hide: Optional[float] = None) -> torch.Tensor:
        """``(B, 1, H', W')``: visible x valid x inside the image, no gradient; from the
        normalised coordinate planes ``(B, 2, H', W')``, which are set to ``hide`` where the
        mask is 0 (in place; None: unchanged).

        Inside the image: the sample point lies within the pixel centres of the image
        (``|x_n| <= 1`` and ``|y_n| <= 1`` in grid_sample's coordinates), so no texel blends
        with the zero padding, and, with ``image_mask``, the four pixels it blends are all image
        content (the bilinear sample of the mask is 1). The original skips texels whose value
        is 0, which includes those sampled outside the image or in a crop's black padding."""
        m = self.model
        seen = None
        if image_mask is not None:
            seen = F.grid_sample(image_mask.to(planes.dtype), planes.permute(0, 2, 3, 1),
                                 mode="bilinear", padding_mode="zeros",
                                 align_corners=True) >= 1.0 - 1e-6
        if self.visibility == "zbuffer":
            _, rotated = theta_to_points(theta, m.mean, m.basis)
            vis = visibility_mask(rotated, m.faces, None, "zbuffer")
            seen = vis if seen is None else seen & (vis != 0)
        # "normals": the normalised grid is s (x, -y) of the rotated points, scaled by positive
        # factors and shifted: its normals' z has the opposite sign of the rotated one's
        faces = m.faces if self.visibility == "normals" else None
        return sampling_mask(planes, faces, m.valid, seen, hide)
