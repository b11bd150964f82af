"""The stages end to end: read a source, prepare (flatten), remesh, write — with progress."""

from __future__ import annotations

import time

import numpy as np
from tqdm.auto import tqdm

from . import contour, geometry_image, remesh
from .errors import AssetError
from .geometry_image import GeometryImage, LandmarkSet
from .prepare import PreparedModel, prepare
from .quality import quality_report
from .sources import READERS

MIN_SIZE, MAX_SIZE = 32, 512


def read_source(source: str, **options):
    """``LinearFaceModel`` from a named source; options are the reader's (folder, mesh, basis)."""
    if source not in READERS:
        raise AssetError(f"unknown source {source!r}; known: {', '.join(sorted(READERS))}")
    if source == "sfm" and options.get("folder") is None:
        from data_recipes import fetch

        options["folder"] = fetch("sfm", progress=False)["sfm_shape_3448.bin"].parent
    return READERS[source](**options)


def to_geometry_image(prepared: PreparedModel, height: int, width: int | None = None) -> GeometryImage:
    """Stage 2: remesh mean, basis and landmarks of ``prepared`` onto an H × W grid."""
    width = height if width is None else width
    for label, value in (("height", height), ("width", width)):
        if not MIN_SIZE <= value <= MAX_SIZE:
            raise AssetError(f"--size: grid {label} must be in {MIN_SIZE}..{MAX_SIZE}, got {value}")
    location = remesh.locate(remesh.grid_uv(height, width), prepared.uv, prepared.faces)
    mean = remesh.remesh_fields(location, prepared.vertices, height, width)
    basis = remesh.remesh_fields(location, prepared.basis, height, width)
    valid = np.where(prepared.fill_face[location.face], 2, 1).astype(np.uint8).reshape(height, width)
    landmarks, checks = {}, {}
    for name, marks in prepared.landmarks.items():
        landmarks[name] = LandmarkSet(marks.names, marks.uv, marks.available)
        defined = marks.vertex >= 0
        checks[name] = (marks.names, marks.uv, prepared.vertices[np.maximum(marks.vertex, 0)], defined)
    contours = {}
    if prepared.contours is not None and "ibug68" in prepared.landmarks:
        ibug = prepared.landmarks["ibug68"]
        contours["ibug68"] = contour.jaw_curves(mean, prepared.vertices, prepared.uv, prepared.contours, ibug.uv, ibug.vertex)
    quality = quality_report(mean, valid, location.distance.reshape(height, width), prepared.report["flipped_triangles"], checks)
    quality["flatten"] = prepared.report
    provenance = {**prepared.provenance, "grid": {"height": height, "width": width}}
    return GeometryImage(
        mean=mean, basis=basis, basis_names=prepared.basis_names, faces=remesh.grid_faces(height, width), valid=valid,
        landmarks=landmarks, source_vertices=prepared.vertices, source_faces=prepared.faces, source_uv=prepared.uv,
        n_identity=prepared.n_identity, n_expression=prepared.n_expression, source=prepared.source,
        provenance=provenance, quality=quality, source_mirror=prepared.mirror, contours=contours,
    )


def load_uv(spec) -> tuple[np.ndarray, object]:
    """A precomputed embedding for ``--uv``: ``(uv (N, 2) in our convention, file path)``.

    ``spec``: ``"paper"`` (the 3dmmasstn recipe's ``BFM_UV.mat``), a ``.mat`` with variable
    ``UV`` in the paper's convention (V = 1 the forehead; converted to v = 1 − V), or a ``.npy``
    ``(N, 2)`` already in ours (u = 0 the subject's right, v = 0 the forehead).
    """
    from pathlib import Path

    from . import matlab
    from .linear_model import require_file

    if str(spec) == "paper":
        from data_recipes import fetch

        spec = fetch("3dmmasstn", progress=False)["BFM_UV.mat"]
    path = require_file(Path(spec))
    if path.suffix.lower() == ".mat":
        return matlab.read_paper_uv(path), path
    if path.suffix.lower() == ".npy":
        try:
            return np.load(path, allow_pickle=False), path
        except ValueError as err:
            raise AssetError(f"cannot read .npy embedding ({err})", path) from None
    raise AssetError("--uv expects 'paper', a .mat (variable UV, the paper's convention) or a .npy (u, v) file", path)


def run_prepare(source: str, n_identity: int, n_expression: int, show_progress: bool = True, uv=None, **options) -> PreparedModel:
    """Read and prepare a source; ``uv``: optional precomputed embedding (see ``load_uv``)."""
    steps = ["read", "merge", "topology", "symmetry", "close holes", "flatten"]
    with tqdm(total=len(steps), desc="flatten", unit="step", disable=not show_progress, leave=False) as bar:
        def advance(name):
            bar.set_postfix_str(name)
            bar.update(1)

        advance("read")
        model = read_source(source, **options)
        given = None
        if uv is not None:
            from .linear_model import input_record

            given, uv_path = load_uv(uv)
            if given.shape != (model.n_vertices, 2):
                raise AssetError(f"--uv: the embedding is {given.shape}, the {source} mesh has {model.n_vertices} vertices", uv_path)
            model.inputs.append(input_record(uv_path))
            model.parameters["uv_file"] = uv_path.name
        prepared = prepare(model, n_identity, n_expression, progress=advance, uv=given)
    return prepared


def build(source: str, out, size: int = 224, n_identity: int = 5, n_expression: int = 5, show_progress: bool = True, uv=None, **options) -> tuple[GeometryImage, dict]:
    """All stages; writes ``out`` atomically and returns the image and per-stage seconds."""
    timings = {}
    start = time.perf_counter()
    prepared = run_prepare(source, n_identity, n_expression, show_progress, uv=uv, **options)
    timings["flatten"] = time.perf_counter() - start
    start = time.perf_counter()
    image = to_geometry_image(prepared, size)
    timings["remesh"] = time.perf_counter() - start
    start = time.perf_counter()
    geometry_image.write_model(out, image)
    timings["write"] = time.perf_counter() - start
    return image, timings
