"""Dataset readers: a list of :class:`Record` per source.

Sources: iBUG / 300-W folders (images with a sibling ``.pts``, 68 points), the AFLW SQLite
database as distributed (``aflw.sqlite``), unlabelled image folders and the synthetic renders
of ``mmstn synth`` (a folder with ``labels.h5``). A record holds no pixels; images are read
by :class:`mmstn_runtime.learning.data.dataset.FaceDataset`.

Data form per record: ``landmarks (L, 2)`` float64 pixels (NaN where missing),
``confidence (L,)`` float32 (0 = missing), ``rect (4,)`` = (x, y, w, h) pixels or None.
"""
from __future__ import annotations

import os
import re
import sqlite3
from dataclasses import dataclass, field
from typing import Dict, List, Optional

import numpy as np

from mmstn_runtime.io import read_pts
from mmstn_runtime.learning.data.schemes import SCHEME_SIZES

__all__ = ["Record", "DatasetError", "IMAGE_EXTENSIONS", "list_images", "read_ibug_folder",
           "read_aflw_sqlite", "read_unlabelled_folder", "read_synthetic", "open_records",
           "AFLW_TABLES", "FACE_SUFFIX"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")

#: the tables (and columns) of the AFLW database that the reader needs
AFLW_TABLES = {
    "Faces": ("face_id", "file_id"),
    "FaceImages": ("file_id", "filepath"),
    "FeatureCoords": ("face_id", "feature_id", "x", "y"),
    "FaceRect": ("face_id", "x", "y", "w", "h"),
    "FacePose": ("face_id", "roll", "pitch", "yaw"),
}


class DatasetError(ValueError):
    """A dataset that cannot be read; the one-line message names the file."""


@dataclass
class Record:
    path: str
    scheme: Optional[str]  # "ibug68", "aflw21" or None (no landmarks)
    landmarks: Optional[np.ndarray] = None  # (L, 2) px, NaN where missing
    confidence: Optional[np.ndarray] = None  # (L,) 0 = missing
    rect: Optional[np.ndarray] = None  # (4,) x, y, w, h px
    extra: Dict = field(default_factory=dict)  # pose (deg), theta, synthetic index, ...


def list_images(root) -> List[str]:
    """Image files under ``root`` (recursive), sorted."""
    root = os.fspath(root)
    out = []
    for d, _, files in os.walk(root):
        for f in files:
            if f.lower().endswith(IMAGE_EXTENSIONS):
                out.append(os.path.join(d, f))
    return sorted(out)


#: ``NAME_<k>``: face k (1..999, no leading zero) of the photo NAME, as in 300-W file names
FACE_SUFFIX = re.compile(r"^(?P<image>.+)_(?P<face>[1-9][0-9]{0,2})$")


def _read_ibug_pts(pts_path) -> np.ndarray:
    try:
        pts = read_pts(pts_path)
    except ValueError as e:
        raise DatasetError(str(e)) from None
    if pts.shape[0] != SCHEME_SIZES["ibug68"]:
        raise DatasetError(f"{pts_path}: has {pts.shape[0]} points, iBUG needs 68")
    return pts


def read_ibug_folder(root) -> List[Record]:
    """iBUG / 300-W: every image under ``root`` with its 68-point ``.pts`` annotation(s).

    One record per face. A face's ``.pts`` is ``STEM.pts`` beside ``STEM.jpg`` (one face, as
    in the cropped mirror), or ``STEM_1.pts``, ``STEM_2.pts``, ... beside ``STEM.jpg`` (the
    official 300-W layout, several faces per photo) when there is no image ``STEM_<k>.*`` of
    its own. ``extra["pts"]`` is the annotation's path, ``extra["face"]`` the k of
    ``STEM_<k>.pts`` (absent for ``STEM.pts``). Images without any .pts file are kept with
    confidence 0 (they still serve the self-supervised losses). Points are read as written
    (the 1-based values of the annotators, see docs/conventions.md).

    Raises:
        DatasetError: a .pts file that is malformed or has a number of points other than 68.
    """
    records = []
    L = SCHEME_SIZES["ibug68"]
    multi: Dict[str, Dict[str, List[int]]] = {}  # folder -> {stem: face numbers}
    for img in list_images(root):
        folder, name = os.path.split(img)
        stem = os.path.splitext(name)[0]
        faces = []  # (pts path, k or None)
        if os.path.isfile(os.path.join(folder, stem + ".pts")):
            faces.append((os.path.join(folder, stem + ".pts"), None))
        if folder not in multi:
            multi[folder] = _faces_by_image(folder)
        faces += [(os.path.join(folder, f"{stem}_{k}.pts"), k) for k in multi[folder].get(stem, [])]
        if not faces:
            records.append(Record(img, "ibug68", np.full((L, 2), np.nan), np.zeros(L, np.float32)))
        for pts_path, k in faces:
            pts = _read_ibug_pts(pts_path)
            conf = np.isfinite(pts).all(1).astype(np.float32)
            extra = {"pts": pts_path} if k is None else {"pts": pts_path, "face": k}
            records.append(Record(img, "ibug68", pts, conf, extra=extra))
    return records


def _faces_by_image(folder: str) -> Dict[str, List[int]]:
    """``{STEM: sorted k}`` for every ``STEM_<k>.pts`` in ``folder`` that has no image
    ``STEM_<k>.*`` of its own (then it belongs to that image)."""
    names = os.listdir(folder)
    image_stems = {os.path.splitext(f)[0] for f in names if f.lower().endswith(IMAGE_EXTENSIONS)}
    out: Dict[str, List[int]] = {}
    for f in names:
        base, ext = os.path.splitext(f)
        m = FACE_SUFFIX.match(base) if ext == ".pts" else None
        if m is not None and base not in image_stems:
            out.setdefault(m.group("image"), []).append(int(m.group("face")))
    return {k: sorted(v) for k, v in out.items()}


def read_unlabelled_folder(root, scheme: Optional[str] = None) -> List[Record]:
    """Every image under ``root``, with no landmarks (confidence 0 for ``scheme`` if given)."""
    recs = []
    for img in list_images(root):
        if scheme is None:
            recs.append(Record(img, None))
        else:
            L = SCHEME_SIZES[scheme]
            recs.append(Record(img, scheme, np.full((L, 2), np.nan), np.zeros(L, np.float32)))
    return recs


def _check_aflw_schema(con, path):
    tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    for table, columns in AFLW_TABLES.items():
        if table not in tables:
            raise DatasetError(f"{path}: not an AFLW database: table {table!r} is missing "
                               f"(expected tables {', '.join(AFLW_TABLES)})")
        have = {r[1] for r in con.execute(f"PRAGMA table_info({table})")}
        missing = [c for c in columns if c not in have]
        if missing:
            raise DatasetError(f"{path}: not an AFLW database: table {table!r} has no column "
                               f"{missing[0]!r}")


def read_aflw_sqlite(path, image_root=None) -> List[Record]:
    """AFLW as distributed: one record per face of ``aflw.sqlite``.

    ``FeatureCoords`` rows give the 21 points (``feature_id`` 1..21); a point with no row is
    missing (NaN, confidence 0). ``FaceRect`` gives the crop rectangle, ``FacePose`` the pose
    (radians in the database, stored as degrees in ``extra["pose_deg"]`` = yaw, pitch, roll).
    Image paths (``FaceImages.filepath``) are relative to ``image_root`` (default: the folder of
    the database, then its ``flickr/`` subfolder).

    Raises:
        DatasetError: not an SQLite file, or a database without the AFLW tables/columns.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: no such AFLW database")
    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        con.execute("SELECT name FROM sqlite_master").fetchall()
    except sqlite3.DatabaseError:
        raise DatasetError(f"{path}: not an SQLite database") from None
    try:
        _check_aflw_schema(con, path)
        root = os.fspath(image_root) if image_root is not None else os.path.dirname(os.path.abspath(path))
        faces = con.execute(
            "SELECT f.face_id, i.filepath, r.x, r.y, r.w, r.h, p.yaw, p.pitch, p.roll "
            "FROM Faces f JOIN FaceImages i ON f.file_id = i.file_id "
            "LEFT JOIN FaceRect r ON r.face_id = f.face_id "
            "LEFT JOIN FacePose p ON p.face_id = f.face_id ORDER BY f.face_id").fetchall()
        coords: Dict[int, list] = {}
        for face_id, fid, x, y in con.execute(
                "SELECT face_id, feature_id, x, y FROM FeatureCoords"):
            coords.setdefault(face_id, []).append((fid, x, y))
    finally:
        con.close()
    records = []
    for face_id, filepath, rx, ry, rw, rh, yaw, pitch, roll in faces:
        lms = np.full((21, 2), np.nan)
        conf = np.zeros(21, np.float32)
        for fid, x, y in coords.get(face_id, []):
            if 1 <= int(fid) <= 21 and x is not None and y is not None:
                lms[int(fid) - 1] = (float(x), float(y))
                conf[int(fid) - 1] = 1.0
        img = os.path.join(root, filepath)
        if not os.path.exists(img) and os.path.exists(os.path.join(root, "flickr", filepath)):
            img = os.path.join(root, "flickr", filepath)
        rect = None if rx is None else np.array([rx, ry, rw, rh], np.float64)
        extra = {"face_id": int(face_id)}
        if yaw is not None:
            extra["pose_deg"] = np.degrees([yaw, pitch, roll])
        records.append(Record(img, "aflw21", lms, conf, rect, extra))
    return records


def read_synthetic(root, landmark_set: Optional[str] = None, jaw: str = "contour") -> List[Record]:
    """Renders of ``mmstn synth`` and faces of ``mmstn profile`` (``root/labels.h5`` +
    ``root/images/``).

    ``extra`` holds ``theta (6 + D,)``, ``pose_deg (3,)`` = yaw, pitch, roll and the render
    index (for the stored visibility); a profiled face also ``source`` (the image it was made
    from) and ``source_face``. ``jaw="3d"``: the landmarks of the 3D convention
    (``landmarks/<set>/points_3d``: the jaw at fixed surface points) instead of ``points``
    (the jaw on the visible silhouette).
    """
    import h5py

    root = os.fspath(root)
    path = os.path.join(root, "labels.h5")
    if not os.path.isfile(path):
        raise DatasetError(f"{root}: no labels.h5 (not a folder written by mmstn synth)")
    from mmstn_format.safe_hdf5 import unsafe_object

    try:
        f = h5py.File(path, "r")
    except OSError:
        raise DatasetError(f"{path}: not an HDF5 file") from None
    with f:
        unsafe = unsafe_object(f)
        if unsafe:
            raise DatasetError(f"{path}: {unsafe}")
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in f["images"][()]]
        theta = f["theta"][()]
        pose = f["pose_deg"][()]
        sets = list(f["landmarks"].keys())
        if landmark_set is None:
            landmark_set = "ibug68" if "ibug68" in sets else sets[0]
        if landmark_set not in sets:
            raise DatasetError(f"{path}: has no landmark set {landmark_set!r} (it has {', '.join(sets)})")
        g = f["landmarks"][landmark_set]
        key = "points_3d" if jaw == "3d" else "points"
        if key not in g:
            raise DatasetError(f"{path}: has no {landmark_set} landmarks of the 3D jaw convention "
                               f"(points_3d; rendered before it existed): use jaw contour")
        lms = g[key][()]
        avail = g["available"][()].astype(np.float32)
        sources = [s.decode() if isinstance(s, bytes) else str(s) for s in f["source"][()]] \
            if "source" in f else None
        source_faces = f["source_face"][()] if "source_face" in f else None
        rects = f["rect"][()] if "rect" in f else None
    records = []
    for i, name in enumerate(names):
        extra = {"theta": theta[i], "pose_deg": pose[i], "synthetic_index": i, "labels": path}
        if sources is not None:
            extra["source"] = os.path.normpath(os.path.join(root, sources[i]))
            if source_faces is not None and int(source_faces[i]) > 0:
                extra["source_face"] = int(source_faces[i])
        rect = None if rects is None else rects[i].astype(np.float64)
        conf = avail * np.isfinite(lms[i]).all(1)  # a point a profiled face could not place: 0
        records.append(Record(os.path.join(root, "images", name), landmark_set,
                              lms[i].astype(np.float64), conf.astype(np.float32), rect, extra))
    return records


def open_records(path, kind: str = "auto", image_root=None, landmark_set: Optional[str] = None,
                 jaw: str = "contour"):
    """Records of a dataset at ``path``; ``kind`` = auto, ibug, aflw, unlabelled, synthetic.

    ``jaw``: the jaw convention wanted (synthetic and profiled folders hold both; iBUG folders
    hold the one they were annotated in: 300-W the contour, AFLW2000-3D the 3D points).

    ``auto``: a file ending in .sqlite/.db is AFLW; a folder with labels.h5 is synthetic; a
    folder with any .pts file is iBUG; any other folder is unlabelled.

    Returns:
        ``(kind, records)``.
    """
    path = os.fspath(path)
    if kind == "auto":
        if os.path.isfile(path) and path.lower().endswith((".sqlite", ".db", ".sqlite3")):
            kind = "aflw"
        elif os.path.isfile(os.path.join(path, "labels.h5")):
            kind = "synthetic"
        elif os.path.isdir(path):
            has_pts = any(f.endswith(".pts") for _, _, fs in os.walk(path) for f in fs)
            kind = "ibug" if has_pts else "unlabelled"
        else:
            raise DatasetError(f"{path}: not a dataset (expected a folder or an AFLW .sqlite file)")
    if kind == "aflw":
        return kind, read_aflw_sqlite(path, image_root)
    if kind == "synthetic":
        return kind, read_synthetic(path, landmark_set, jaw)
    if kind == "ibug":
        return kind, read_ibug_folder(path)
    if kind == "unlabelled":
        return kind, read_unlabelled_folder(path, landmark_set)
    raise DatasetError(f"unknown dataset kind {kind!r} (auto, ibug, aflw, unlabelled, synthetic)")
