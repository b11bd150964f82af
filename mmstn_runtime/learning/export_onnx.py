"""ONNX export of a trained localiser and of the STN's texture sampler (``mmstn export --onnx``).

Two graphs, each with a dynamic batch axis, written by torch's exporter (``torch.export`` ->
ONNX, opset 18):

- ``localiser``: ``images (B, 3, S, S)`` RGB in [0, 1], S the checkpoint's
  ``data.input_size`` -> ``theta (B, 6 + D)``. The localiser's input normalisation is part of
  the graph.
- ``stn`` (optional): ``images (B, 3, S, S)``, ``theta (B, 6 + D)`` -> ``texture (B, 3, H', W')``
  and ``mask (B, 1, H', W')``, H' x W' the model's grid. Visibility "normals" or "none" (the
  z-buffer is a per-call scatter that is not exported). No landmarks.

Why the STN graph is :class:`ExportableSTN` and not ``MorphableSTN`` itself: torch.export cannot
trace ``MorphableSTN.forward`` as it is, for three reasons found with torch 2.13 / onnxscript
0.7 (docs/runtime.md, "Export to ONNX"):

1. ``check_theta``'s ``bool(torch.isfinite(theta).all())`` is a data-dependent guard
   (``GuardOnDataDependentSymNode: Eq(u0, 1)``);
2. the per-model caches (``GeometryImageModel.stacked_basis``, ``MorphableSTN._landmark_stencil``)
   key on ``Tensor.data_ptr()``, which a FakeTensor does not have;
3. with those two out of the way, the decomposition step (step 2/3) failed on the in-place
   ``grid.masked_fill_(mask == 0, -4.0)`` on the permuted view of the grid ("Cannot view a
   tensor with shape (2, 2, 12544) and strides (25088, 1, 2) as (4, 12544)"); the STN now
   hides masked samples with an in-place multiply-add on the grid planes
   (``visibility.sampling_mask``, commit acc4ca8), not re-tried through torch.export.

So :class:`ExportableSTN` recomposes the same stages from the same core functions
(``projection_rows``, ``scale_rows``, ``project_rows``, ``vertex_normal_z``, ``grid_sample``)
with the theta-independent tensors (the stacked basis, the valid mask) gathered once as
buffers, and the masking out of place (``torch.where``) on the coordinate planes. The parity test
(tests/runtime/test_export_onnx.py) compares the ONNX graph with ``MorphableSTN.forward``
itself, so the two cannot drift apart unnoticed.

Checkpoints are read only through :func:`~mmstn_runtime.learning.checkpoint.load_for_inference`
(``torch.load(weights_only=True)``); nothing here unpickles a user file.
"""
from __future__ import annotations

import contextlib
import os
from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["ExportError", "ExportableSTN", "export_localiser", "export_stn", "export_loaded",
           "export_checkpoint",
           "OPSET", "STN_VISIBILITY"]

OPSET = 18
#: the visibility modes the exported STN reproduces
STN_VISIBILITY = ("normals", "none")
#: the largest batch the graphs are traced for (a symbolic bound, not an allocation)
MAX_BATCH = 4096


class ExportError(ValueError):
    """An export that cannot be done (a missing exporter, an existing output, an unsupported
    STN); the one-line message names the file or the reason."""


class ExportableSTN(nn.Module):
    """``(images (B, 3, H, W), theta (B, 6 + D)) -> (texture, mask)``: the texture and mask of
    ``MorphableSTN(model, visibility=...)`` for ``H x W`` images, out of place and without
    Python-side caches, so that torch.export traces it (see the module's docstring)."""

    def __init__(self, stn, image_size: int):
        super().__init__()
        from mmstn_runtime.core.stn import MorphableSTN

        if not isinstance(stn, MorphableSTN):
            raise ExportError(f"expected a MorphableSTN, got {type(stn).__name__}")
        _check_visibility(stn)
        from mmstn_runtime.core.geometry import vertex_normal_z

        m = stn.model
        with torch.no_grad():
            self.register_buffer("stacked", m.stacked_basis().detach().clone().float())
            self.register_buffer("keep", (m.valid > 0).float().clone())
            # the faces stay a real tensor outside the traced state: vertex_normal_z's layout
            # cache keys on their data_ptr (computed here once, then a hit while tracing)
            self._faces = (m.faces,)
            vertex_normal_z(torch.zeros(1, int(m.height), int(m.width), 2), m.faces)
            # grid_sample's coordinates straight from the product: x_n = 2 x / (W - 1) - 1
            size = float(image_size)
            self.register_buffer("factor", torch.tensor([2.0 / (size - 1), 2.0 / (size - 1)]))
        self.height, self.width = int(m.height), int(m.width)
        self.visibility = stn.visibility
        self.image_size = int(image_size)

    def forward(self, images: torch.Tensor, theta: torch.Tensor):
        from mmstn_runtime.core.geometry import vertex_normal_z
        from mmstn_runtime.core.grid import project_rows, projection_rows, scale_rows

        B = theta.shape[0]
        rows = projection_rows(theta)  # (B, 2, Q)
        offset = -torch.ones_like(self.factor)
        planes = project_rows(scale_rows(rows, self.factor, offset), self.stacked) \
            .reshape(B, 2, self.height, self.width)  # (B, 2, H', W'): x_n and y_n planes
        # the mask and the masking on the planes: one transpose to grid_sample's (B, H', W', 2)
        # (onnxruntime materialises every permute; at batch 64 they were a third of its time)
        if self.visibility == "normals":  # image frame: visible where the normal's z is < 0
            nz = vertex_normal_z(planes.permute(0, 2, 3, 1), self._faces[0])
            seen = (nz < 0).to(planes.dtype) * self.keep
        else:
            seen = self.keep.expand(B, self.height, self.width)
        inside = (planes.abs() <= 1.0).all(1).to(planes.dtype)
        mask = (seen * inside)[:, None]  # (B, 1, H', W')
        planes = torch.where(mask == 0, torch.full_like(planes, -4.0), planes)
        texture = F.grid_sample(images, planes.permute(0, 2, 3, 1), mode="bilinear",
                                padding_mode="zeros", align_corners=True)
        return texture, mask


def _check_visibility(stn) -> None:
    if stn.visibility not in STN_VISIBILITY:
        raise ExportError(f"the STN's visibility {stn.visibility!r} is not exported (only "
                          f"{', '.join(STN_VISIBILITY)}); export the localiser alone (--no-stn)")


def _require_exporter() -> None:
    for name, extra in (("onnx", "onnx"), ("onnxscript", "onnxscript")):
        try:
            __import__(name)
        except ImportError:
            raise ExportError(f"the ONNX export needs the package {extra} (pip install "
                              f"'mmstn[onnx]')") from None


def _check_output(path, overwrite: bool) -> str:
    path = os.fspath(path)
    if os.path.isdir(path):
        raise ExportError(f"{path}: is a folder, expected an .onnx file path")
    if os.path.exists(path) and not overwrite:
        raise ExportError(f"{path}: exists; pass --overwrite to replace it")
    return path


def _write(program, path) -> None:
    """Save an ONNXProgram to ``path`` atomically (one file, the weights inside)."""
    from mmstn_format.atomic import atomic_path

    with atomic_path(path) as temporary:
        program.save(os.fspath(temporary), external_data=False)


@contextlib.contextmanager
def _quiet():
    """The exporter prints its progress ("[torch.onnx] ...") on stdout: keep the CLI to one line."""
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        yield


def _summary(error: BaseException) -> str:
    """One line of an exporter error: its "Exception summary" line where it has one."""
    import re

    lines = [re.sub(r"\x1b\[[0-9;]*m", "", ln).strip() for ln in str(error).splitlines()]
    lines = [ln for ln in lines if ln]
    for i, ln in enumerate(lines):
        if ln.startswith("## Exception summary") and i + 1 < len(lines):
            return lines[i + 1]
    return lines[0] if lines else type(error).__name__


def _export(module, args, input_names, output_names, path):
    batch = torch.export.Dim("batch", min=1, max=MAX_BATCH)
    dynamic = {name: {0: batch} for name in input_names}
    import warnings

    try:
        with _quiet(), torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the exporter's deprecation and naming notes
            program = torch.onnx.export(module, args, dynamo=True, opset_version=OPSET,
                                        input_names=list(input_names),
                                        output_names=list(output_names),
                                        dynamic_shapes=dynamic, optimize=True, verbose=False)
    except Exception as e:  # the exporter's errors are pages long: keep the first line
        raise ExportError(f"{path}: torch.onnx.export failed: {_summary(e)}") from None
    _write(program, path)


def export_localiser(localiser, input_size: int, path, overwrite: bool = False) -> str:
    """Write ``localiser`` as ONNX: ``images (B, 3, S, S)`` in [0, 1] -> ``theta (B, 6 + D)``."""
    _require_exporter()
    path = _check_output(path, overwrite)
    localiser = localiser.eval()
    example = torch.rand(2, 3, int(input_size), int(input_size), generator=torch.Generator().manual_seed(0))
    _export(localiser, (example,), ("images",), ("theta",), path)
    return path


def export_stn(stn, image_size: int, path, overwrite: bool = False) -> str:
    """Write the STN's sampler as ONNX: ``images, theta -> texture, mask`` (:class:`ExportableSTN`)."""
    _require_exporter()
    path = _check_output(path, overwrite)
    from mmstn_runtime.learning.localiser import theta_bias

    module = ExportableSTN(stn, image_size).eval()
    g = torch.Generator().manual_seed(0)
    images = torch.rand(2, 3, int(image_size), int(image_size), generator=g)
    # an example theta: a frontal face at the image centre, 60 % of its width
    theta = theta_bias(stn.model.n_basis, int(image_size), stn.model.width_mm()).repeat(2, 1)
    _export(module, (images, theta), ("images", "theta"), ("texture", "mask"), path)
    return path


def export_loaded(stn, localiser, cfg, out_dir, with_stn: bool = True,
                  overwrite: bool = False) -> dict:
    """Export a loaded checkpoint (:func:`~mmstn_runtime.learning.checkpoint.load_for_inference`'s
    ``(stn, localiser, cfg)``) into ``out_dir``: ``localiser.onnx``, ``stn.onnx`` (unless
    ``with_stn`` is False) and ``export.json`` (inputs, outputs, theta's layout). Every output
    is checked before anything is written; each is written atomically. Returns export.json's
    content with the paths."""
    import json

    from mmstn_format.atomic import write_text

    _require_exporter()
    size = int(cfg["data"]["input_size"])
    out_dir = os.fspath(out_dir)
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise ExportError(f"{out_dir}: exists and is not a folder")
    loc_path = _check_output(os.path.join(out_dir, "localiser.onnx"), overwrite)
    stn_path = _check_output(os.path.join(out_dir, "stn.onnx"), overwrite) if with_stn else None
    meta_path = _check_output(os.path.join(out_dir, "export.json"), overwrite)
    if with_stn:
        _check_visibility(stn)
    D = stn.model.n_basis
    export_localiser(localiser, size, loc_path, overwrite=True)
    if with_stn:
        export_stn(stn, size, stn_path, overwrite=True)
    doc = {
        "format": "mmstn-onnx-1", "opset": OPSET, "torch": torch.__version__,
        "input_size": size, "n_params": 6 + D,
        "theta": {"r": [0, 3], "t": [3, 5], "log_s": [5, 6], "alpha": [6, 6 + D]},
        "localiser": {"file": os.path.basename(loc_path),
                      "inputs": {"images": ["B", 3, size, size]},
                      "outputs": {"theta": ["B", 6 + D]},
                      "images": "float32 RGB in [0, 1]"},
    }
    if with_stn:
        doc["stn"] = {"file": os.path.basename(stn_path), "visibility": stn.visibility,
                      "inputs": {"images": ["B", 3, size, size], "theta": ["B", 6 + D]},
                      "outputs": {"texture": ["B", 3, stn.model.height, stn.model.width],
                                  "mask": ["B", 1, stn.model.height, stn.model.width]}}
    write_text(meta_path, json.dumps(doc, indent=2) + "\n")
    return dict(doc, paths={"localiser": loc_path, "stn": stn_path, "meta": meta_path})


def export_checkpoint(checkpoint, out_dir, with_stn: bool = True, overwrite: bool = False,
                      model_path: Optional[str] = None) -> dict:
    """:func:`export_loaded` of the checkpoint at ``checkpoint`` (read with
    ``torch.load(weights_only=True)``)."""
    from mmstn_runtime.learning.checkpoint import load_for_inference

    stn, localiser, cfg = load_for_inference(checkpoint, model_path=model_path)
    return export_loaded(stn, localiser, cfg, out_dir, with_stn, overwrite)
