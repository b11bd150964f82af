"""HDF5 files from users: refuse what could read other files, and checksum the datasets.

A model or label file may only hold its own data: an external link, a soft link, a virtual
dataset or a dataset with external raw storage could make a reader open any local file (or
block on a FIFO), so :func:`unsafe_object` names the first such object before anything is
read. :func:`datasets_sha256` hashes every dataset of a file generically (a dataset added
later is covered without naming it). mmstn_assets and mmstn_runtime both use these functions
(this module imports neither torch nor either package).
"""
from __future__ import annotations

import hashlib
from typing import Optional

import h5py
import numpy as np

__all__ = ["unsafe_object", "datasets_sha256", "CHECKSUM_ATTR"]

CHECKSUM_ATTR = "datasets_sha256"


def unsafe_object(f: h5py.Group) -> Optional[str]:
    """The first object that points outside the file's own storage, described in a few words
    ("basis_names is an external link to /etc/passwd"), or None. Reads no dataset values."""
    problems = []

    def link(name, info):
        if problems:
            return 1
        if isinstance(info, h5py.ExternalLink):
            problems.append(f"{name} is an external link to {info.filename}:{info.path} "
                            "(refused: a model file must hold its own data)")
        elif isinstance(info, h5py.SoftLink):
            problems.append(f"{name} is a soft link to {info.path} (refused)")
        elif not isinstance(info, h5py.HardLink):  # a user-defined link class
            problems.append(f"{name} is a {type(info).__name__} (refused)")
        return None

    f.visititems_links(link)
    if problems:
        return problems[0]

    def item(name, obj):
        if isinstance(obj, h5py.Dataset):
            if obj.is_virtual:
                problems.append(f"{name} is a virtual dataset (refused: a model file must hold "
                                "its own data)")
                return 1
            if obj.external:
                problems.append(f"{name} has external storage in {obj.external[0][0]!r} "
                                "(refused: a model file must hold its own data)")
                return 1
        return None

    f.visititems(item)
    return problems[0] if problems else None


def datasets_sha256(f: h5py.Group) -> str:
    """sha256 (hex) over every dataset of ``f``, in sorted path order: per dataset its path,
    dtype kind and shape, then its values (little-endian C order; strings as utf-8, each
    prefixed by its length). Attributes are not included. Call :func:`unsafe_object` first."""
    names = []
    f.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
    digest = hashlib.sha256()
    for name in sorted(names):
        ds = f[name]
        digest.update(name.encode("utf-8") + b"\0")
        if h5py.check_string_dtype(ds.dtype) is not None:
            values = np.asarray(ds.asstr()[()], dtype=object).ravel()
            digest.update(b"str" + repr(ds.shape).encode() + b"\0")
            for value in values:
                raw = str(value).encode("utf-8")
                digest.update(len(raw).to_bytes(8, "little") + raw)
        else:
            values = np.ascontiguousarray(ds[()])
            values = values.astype(values.dtype.newbyteorder("<"), copy=False)
            digest.update(values.dtype.str.encode() + repr(ds.shape).encode() + b"\0")
            digest.update(values.tobytes())
    return digest.hexdigest()
