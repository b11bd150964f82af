"""The HDF5 geometry-image model file, schema v1: writer, reader and validator.

See docs/model-format.md for every dataset. All lengths are mm; the grid is H × W with grid
vertex k = row·W + col (row 0 forehead, column 0 the subject's right).
"""

from __future__ import annotations

import dataclasses
import json

import h5py
import numpy as np

from mmstn_format.atomic import atomic_path
from .contour import ContourCurves
from .errors import AssetError
from mmstn_format.files import not_a_regular_file
from mmstn_format.ranges import attr_text, length_problem, unit_square_problem, units_problem
from mmstn_format.safe_hdf5 import CHECKSUM_ATTR, datasets_sha256, probe_readable, unsafe_object
from mmstn_format.schema import MODEL_FORMAT as FORMAT, MODEL_FORMAT_VERSION as FORMAT_VERSION, MODEL_UNITS

REQUIRED_ATTRS = ("format", "format_version", "units", "height", "width", "n_identity", "n_expression", "source", "provenance")


@dataclasses.dataclass
class LandmarkSet:
    names: list[str]
    uv: np.ndarray  # (L, 2) float
    available: np.ndarray  # (L,) bool


@dataclasses.dataclass
class GeometryImage:
    """Everything in a model file, as numpy arrays."""

    mean: np.ndarray  # (H, W, 3) mm
    basis: np.ndarray  # (D, H, W, 3) mm per unit alpha
    basis_names: list[str]
    faces: np.ndarray  # (F, 3) grid triangles
    valid: np.ndarray  # (H, W) uint8: 1 surface, 2 closed hole
    landmarks: dict[str, LandmarkSet]
    source_vertices: np.ndarray  # (N, 3)
    source_faces: np.ndarray  # (M, 3)
    source_uv: np.ndarray  # (N, 2)
    n_identity: int
    n_expression: int
    source: str
    provenance: dict
    quality: dict = dataclasses.field(default_factory=dict)
    source_mirror: np.ndarray | None = None  # (N,) mirror vertex of each source vertex
    contours: dict[str, ContourCurves] = dataclasses.field(default_factory=dict)  # optional jaw curves per set

    @property
    def height(self) -> int:
        return int(self.mean.shape[0])

    @property
    def width(self) -> int:
        return int(self.mean.shape[1])


def _strings(values) -> np.ndarray:
    return np.array([str(v) for v in values], dtype=h5py.string_dtype("utf-8"))


def write_model(path, image: GeometryImage) -> None:
    """Write ``image`` to ``path`` atomically (temporary file, then rename)."""
    problems = validate_arrays(image)
    if problems:
        raise AssetError(f"refusing to write an invalid model: {problems[0]}", path)
    with atomic_path(path) as temporary:
        with h5py.File(temporary, "w") as f:
            f.attrs.update({
                "format": FORMAT, "format_version": FORMAT_VERSION, "units": MODEL_UNITS,
                "height": image.height, "width": image.width,
                "n_identity": image.n_identity, "n_expression": image.n_expression,
                "source": image.source,
                "provenance": json.dumps(image.provenance, sort_keys=True),
                "quality": json.dumps(image.quality, sort_keys=True),
            })
            f.create_dataset("mean", data=image.mean.astype(np.float32))
            f.create_dataset("basis", data=image.basis.astype(np.float32))
            f.create_dataset("basis_names", data=_strings(image.basis_names))
            f.create_dataset("faces", data=image.faces.astype(np.int32))
            f.create_dataset("valid", data=image.valid.astype(np.uint8))
            for name, marks in image.landmarks.items():
                group = f.create_group(f"landmarks/{name}")
                group.create_dataset("names", data=_strings(marks.names))
                group.create_dataset("uv", data=marks.uv.astype(np.float32))
                group.create_dataset("available", data=marks.available.astype(np.uint8))
            for name, curves in image.contours.items():
                _write_contour(f.create_group(f"landmarks/{name}/contour"), curves)
            source = f.create_group("source")
            source.create_dataset("vertices", data=image.source_vertices.astype(np.float32))
            source.create_dataset("faces", data=image.source_faces.astype(np.int32))
            source.create_dataset("uv", data=image.source_uv.astype(np.float32))
            if image.source_mirror is not None:
                source.create_dataset("mirror", data=image.source_mirror.astype(np.int32))
        with h5py.File(temporary, "r+") as f:  # after every dataset is written, whatever they are
            f.attrs[CHECKSUM_ATTR] = datasets_sha256(f)


def file_checksum_state(path) -> str:
    """:func:`checksum_state` of the file at ``path`` (call :func:`validate_file` first)."""
    with h5py.File(path, "r") as f:
        return checksum_state(f)


def checksum_state(f: h5py.File) -> str:
    """``"ok"``, ``"no checksum"`` (a file written before checksums) or ``"mismatch"``."""
    if CHECKSUM_ATTR not in f.attrs:
        return "no checksum"
    stored = f.attrs[CHECKSUM_ATTR]
    stored = stored.decode() if isinstance(stored, bytes) else str(stored)
    return "ok" if stored == datasets_sha256(f) else "mismatch"


CONTOUR_DATASETS = ("point", "uv", "count", "outward", "frontal")


def _write_contour(group, curves: ContourCurves) -> None:
    """``landmarks/<set>/contour``: the jaw curves (docs/model-format.md, mmstn_assets.contour)."""
    group.create_dataset("point", data=curves.point.astype(np.int32))
    group.create_dataset("uv", data=curves.uv.astype(np.float32))
    group.create_dataset("count", data=curves.count.astype(np.int32))
    group.create_dataset("outward", data=curves.outward.astype(np.float32))
    group.create_dataset("frontal", data=curves.frontal.astype(np.float32))


def _read_contours(f) -> dict[str, ContourCurves]:
    return {name: ContourCurves(**{key: group[f"contour/{key}"][()] for key in CONTOUR_DATASETS})
            for name, group in (f["landmarks"].items() if "landmarks" in f else []) if "contour" in group}


def _contour_problems(name: str, curves: ContourCurves, n_points: int) -> list[str]:
    k = len(curves.point)
    shapes = {"uv": curves.uv.shape, "count": curves.count.shape, "outward": curves.outward.shape, "frontal": curves.frontal.shape}
    if curves.uv.ndim != 3 or shapes != {"uv": (k, curves.uv.shape[1], 2), "count": (k,), "outward": (k, 3), "frontal": (k, 2)}:
        return [f"landmarks/{name}/contour: point, uv (K, C, 2), count, outward (K, 3) and frontal (K, 2) disagree in shape"]
    if k and (curves.point.min() < 0 or curves.point.max() >= n_points):
        return [f"landmarks/{name}/contour/point must index the set's {n_points} points"]
    if k and (curves.count.min() < 1 or curves.count.max() > curves.uv.shape[1]):
        return [f"landmarks/{name}/contour/count must lie in 1..{curves.uv.shape[1]}"]
    if not np.isfinite(curves.uv).all() or (curves.uv < 0).any() or (curves.uv > 1).any():
        return [f"landmarks/{name}/contour/uv must lie in [0, 1]"]
    if not np.isfinite(curves.outward).all():
        return [f"landmarks/{name}/contour/outward has NaN/Inf values"]
    return []


def _decode(values) -> list[str]:
    return [v.decode("utf-8") if isinstance(v, bytes) else str(v) for v in values]


def read_model(path) -> GeometryImage:
    """Read and validate a model file; AssetError (naming the file) when it is not schema v1."""
    problems = validate_file(path)
    if problems:
        raise AssetError(problems[0], path)
    with h5py.File(path, "r") as f:
        landmarks = {
            name: LandmarkSet(names=_decode(group["names"][()]), uv=group["uv"][()], available=group["available"][()].astype(bool))
            for name, group in f["landmarks"].items()
        } if "landmarks" in f else {}
        attrs = f.attrs
        return GeometryImage(
            mean=f["mean"][()], basis=f["basis"][()], basis_names=_decode(f["basis_names"][()]),
            faces=f["faces"][()], valid=f["valid"][()], landmarks=landmarks,
            source_vertices=f["source/vertices"][()], source_faces=f["source/faces"][()], source_uv=f["source/uv"][()],
            n_identity=int(np.asarray(attrs["n_identity"]).reshape(())), n_expression=int(np.asarray(attrs["n_expression"]).reshape(())),
            source=attr_text(attrs["source"]), provenance=json.loads(attr_text(attrs["provenance"])),
            quality=json.loads(attr_text(attrs["quality"])) if "quality" in attrs else {},
            source_mirror=f["source/mirror"][()] if "source/mirror" in f else None, contours=_read_contours(f),
        )


def validate_arrays(image: GeometryImage) -> list[str]:
    """Schema checks on in-memory arrays; returns problems (empty when valid)."""
    problems = []
    h, w = image.mean.shape[:2]
    d = image.basis.shape[0]
    if image.mean.shape != (h, w, 3):
        problems.append(f"mean must be (H, W, 3), got {image.mean.shape}")
    if image.basis.shape[1:] != (h, w, 3):
        problems.append(f"basis must be (D, {h}, {w}, 3), got {image.basis.shape}")
    if len(image.basis_names) != d:
        problems.append(f"basis_names has {len(image.basis_names)} names for {d} components")
    if image.n_identity + image.n_expression != d:
        problems.append(f"n_identity + n_expression = {image.n_identity + image.n_expression}, basis has {d} components")
    for label, array in (("mean", image.mean), ("basis", image.basis), ("source/vertices", image.source_vertices)):
        if not np.isfinite(array).all():
            problems.append(f"{label} has NaN/Inf values")
        elif length_problem(label, array):  # |value| <= MAX_ABS_MM (mmstn_format.ranges)
            problems.append(length_problem(label, array))
    if not np.isfinite(image.source_uv).all():
        problems.append("source/uv has NaN/Inf values")
    elif unit_square_problem("source/uv", image.source_uv):
        problems.append(unit_square_problem("source/uv", image.source_uv))
    if image.faces.ndim != 2 or image.faces.shape[1] != 3 or image.faces.min() < 0 or image.faces.max() >= h * w:
        problems.append(f"faces must be (F, 3) indices into the {h}×{w} grid")
    if image.valid.shape != (h, w) or not np.isin(image.valid, (0, 1, 2)).all():
        problems.append("valid must be (H, W) with values 0, 1, 2")
    n = len(image.source_vertices)
    if image.source_uv.shape != (n, 2):
        problems.append(f"source/uv must be ({n}, 2), got {image.source_uv.shape}")
    if len(image.source_faces) and (image.source_faces.min() < 0 or image.source_faces.max() >= n):
        problems.append("source/faces index beyond source/vertices")
    for name, marks in image.landmarks.items():
        count = len(marks.names)
        if marks.uv.shape != (count, 2) or marks.available.shape != (count,):
            problems.append(f"landmarks/{name}: names, uv and available disagree in length")
        elif not np.isfinite(marks.uv).all() or unit_square_problem("", marks.uv):
            problems.append(f"landmarks/{name}/uv must lie in [0, 1]")
    for name, curves in image.contours.items():
        count = len(image.landmarks[name].names) if name in image.landmarks else 0
        problems += _contour_problems(name, curves, count)
    return problems


def validate_file(path) -> list[str]:
    """Schema checks on a file; returns problems (empty when valid). Never raises for bad content;
    never hangs on it (the whole file is read once in a child process first)."""
    not_regular = not_a_regular_file(path)  # never opened: a FIFO would block the reader
    if not_regular is not None:
        return ["file not found" if not_regular == "no such file" else not_regular]
    problem = probe_readable(path)
    if problem is not None:
        return [problem]
    try:
        f = h5py.File(path, "r")
    except FileNotFoundError:
        return ["file not found"]
    except OSError as err:
        return [f"not an HDF5 file ({str(err).splitlines()[0]})"]
    with f:
        unsafe = unsafe_object(f)
        if unsafe:
            return [unsafe]
        missing = [a for a in REQUIRED_ATTRS if a not in f.attrs]
        if missing:
            return [f"missing root attributes {', '.join(missing)}"]
        texts = {}
        for key in ("format", "units", "source", "provenance", "quality"):
            if key in f.attrs:
                texts[key] = attr_text(f.attrs[key])
                if texts[key] is None:
                    value = np.asarray(f.attrs[key])
                    return [f"attribute {key} is {'an array of shape ' + str(value.shape) if value.shape else repr(value.tolist())}, "
                            "expected a string"]
        if texts["format"] != FORMAT:
            return [f"format is {texts['format']!r}, expected {FORMAT!r}"]
        numbers = {}
        for key in ("format_version", "height", "width", "n_identity", "n_expression"):
            try:
                numbers[key] = int(np.asarray(f.attrs[key]).reshape(()))
            except (TypeError, ValueError):
                return [f"attribute {key} is {f.attrs[key]!r}, expected an integer"]
        version = numbers["format_version"]
        if version != FORMAT_VERSION:
            return [f"format_version {version} is not supported (this reader knows {FORMAT_VERSION})"]
        units = units_problem(f.attrs)
        if units:
            return [units]
        needed = ["mean", "basis", "basis_names", "faces", "valid", "source/vertices", "source/faces", "source/uv"]
        absent = [k for k in needed if k not in f]
        if absent:
            return [f"missing datasets {', '.join(absent)}"]
        not_data = [k for k in needed if not isinstance(f[k], h5py.Dataset)]
        if not_data:
            return [f"{not_data[0]} is a group, expected a dataset"]
        if checksum_state(f) == "mismatch":
            return [f"the datasets do not match the stored {CHECKSUM_ATTR} (the file is corrupt "
                    "or was changed after it was written)"]
        expected_dtypes = {"mean": np.float32, "basis": np.float32, "faces": np.int32, "valid": np.uint8}
        for key, dtype in expected_dtypes.items():
            if f[key].dtype != dtype:
                return [f"{key} has dtype {f[key].dtype}, expected {np.dtype(dtype)}"]
        h, w = numbers["height"], numbers["width"]
        if f["mean"].shape != (h, w, 3):
            return [f"mean is {f['mean'].shape}, attributes say ({h}, {w}, 3)"]
        landmarks = {}
        for name, group in (f["landmarks"].items() if "landmarks" in f else []):
            if not isinstance(group, h5py.Group) or not all(k in group for k in ("names", "uv", "available")):
                return [f"landmarks/{name} needs names, uv and available"]
            landmarks[name] = LandmarkSet(_decode(group["names"][()]), group["uv"][()], group["available"][()].astype(bool))
            if "contour" in group and not all(key in group["contour"] for key in CONTOUR_DATASETS):
                return [f"landmarks/{name}/contour needs {', '.join(CONTOUR_DATASETS)}"]
        try:
            provenance = json.loads(texts["provenance"])
        except json.JSONDecodeError:
            return ["provenance is not JSON"]
        try:
            quality = json.loads(texts.get("quality", "{}"))
        except json.JSONDecodeError:
            return ["quality is not JSON"]
        if not isinstance(provenance, dict) or not isinstance(quality, dict):
            return [f"{'provenance' if not isinstance(provenance, dict) else 'quality'} is JSON but not an object"]
        image = GeometryImage(
            mean=f["mean"][()], basis=f["basis"][()], basis_names=_decode(f["basis_names"][()]), faces=f["faces"][()],
            valid=f["valid"][()], landmarks=landmarks, source_vertices=f["source/vertices"][()],
            source_faces=f["source/faces"][()], source_uv=f["source/uv"][()], n_identity=numbers["n_identity"],
            n_expression=numbers["n_expression"], source=texts["source"], provenance=provenance,
            contours=_read_contours(f))
    return validate_arrays(image)
