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
import os
import time
from typing import Optional

import h5py
import numpy as np

from mmstn_format.files import not_a_regular_file

__all__ = ["unsafe_object", "datasets_sha256", "CHECKSUM_ATTR", "probe_readable", "PROBE_SECONDS",
           "claimed_bytes", "claim_problem", "MAX_EXPANSION", "CLAIM_SLACK_BYTES"]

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


#: how long a complete read of a model-sized file may take in the probe (a 12 MB model file
#: reads in about 0.05 s here); past it the file is taken as damaged
PROBE_SECONDS = 20.0


#: what the values of a file may add up to, read, per byte of the file: the writer stores
#: every dataset uncompressed (a build reads back 0.98-1.0 times its size); 16 leaves room for
#: a file repacked with compression (float32 shapes compress far less than 16:1)
MAX_EXPANSION = 16
#: plus this much, for small files whose values are mostly metadata
CLAIM_SLACK_BYTES = 16 << 20
#: bytes counted per element of a variable-length type (a string read becomes a Python object)
_VLEN_ELEMENT_BYTES = 64


def _element_bytes(dtype) -> int:
    if dtype.hasobject or h5py.check_vlen_dtype(dtype) is not None:
        return max(dtype.itemsize, _VLEN_ELEMENT_BYTES)
    return dtype.itemsize


def claimed_bytes(f: h5py.Group):
    """``(total, largest, largest_bytes)``: the bytes every dataset and attribute of ``f``
    would take read into memory, from their declared shapes and dtypes only (no value is read:
    a chunked dataset may declare 60 GB and store one chunk, or gzip may hold 2.4 GB of zeros in
    4 MB), and the object that claims most."""
    claims = []

    def attrs_of(name, obj):
        for key in obj.attrs:
            aid = obj.attrs.get_id(key)
            n = int(np.prod(aid.shape, dtype=np.float64)) if aid.shape else 1
            claims.append((n * _element_bytes(aid.dtype), f"{name or '/'} attribute {key}"))

    def visit(name, obj):
        attrs_of(name, obj)
        if isinstance(obj, h5py.Dataset):
            n = int(np.prod(obj.shape, dtype=np.float64)) if obj.shape else 1
            claims.append((n * _element_bytes(obj.dtype), name))
        return None

    attrs_of("", f)
    f.visititems(visit)
    if not claims:
        return 0, None, 0
    largest_bytes, largest = max(claims)
    return sum(c for c, _ in claims), largest, largest_bytes


def claim_problem(f: h5py.Group, file_size: int) -> Optional[str]:
    """None when what ``f`` declares fits what a ``file_size``-byte file can hold
    (:data:`MAX_EXPANSION` times its size plus :data:`CLAIM_SLACK_BYTES`), else the problem
    (issue 18: an 843 KB file claiming huge datasets made inspect take 6.3 GB and 14 s).
    Reads metadata only: call it before reading any value."""
    total, largest, largest_bytes = claimed_bytes(f)
    limit = MAX_EXPANSION * int(file_size) + CLAIM_SLACK_BYTES
    if total <= limit:
        return None
    return (f"its datasets and attributes claim {total} bytes ({largest}: {largest_bytes}), more than a "
            f"{file_size}-byte file can hold (at most {limit}; refused before reading)")


def _read_everything(path: str) -> str:
    """Open ``path`` and read every attribute and dataset the readers could touch; "" when it
    all reads, else the problem in a few words. Runs in the probe's child process. What the
    file declares is bounded by its size (:func:`claim_problem`) before any value is read."""
    size = os.path.getsize(path)
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        return f"not an HDF5 file ({str(e).splitlines()[0] if str(e) else type(e).__name__})"
    with f:
        unsafe = unsafe_object(f)
        if unsafe:
            return unsafe
        claim = claim_problem(f, size)
        if claim:
            return claim

        def visit(name, obj):
            for key in obj.attrs:
                obj.attrs[key]
            if isinstance(obj, h5py.Dataset):
                obj[()]
            return None

        for key in f.attrs:
            f.attrs[key]
        f.visititems(visit)
        return ""


def probe_readable(path, timeout: Optional[float] = None) -> Optional[str]:
    """Read the whole HDF5 file ``path`` once in a forked child process, so that a damaged
    file that makes libhdf5 spin (a zeroed block can loop it forever, issue 18) or crash
    cannot take the caller with it: None when it reads completely within ``timeout`` seconds,
    else the problem ("reading it did not finish in 20 s", "reading it crashed", or the
    reader's error; "not a regular file (a FIFO)" without opening anything). ``timeout`` defaults to :data:`PROBE_SECONDS`. Where ``os.fork`` is missing
    (Windows) it returns None without probing."""
    path = os.fspath(path)
    timeout = PROBE_SECONDS if timeout is None else float(timeout)
    not_regular = not_a_regular_file(path)
    if not_regular is not None:  # a FIFO is never opened (it would block the child's open)
        return not_regular
    if not hasattr(os, "fork"):
        return None
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: read, report, exit without running the parent's cleanup
        code = 0
        try:
            os.close(r)
            try:
                msg = _read_everything(path)
            except BaseException as e:  # noqa: BLE001 - anything the reader raises is the answer
                text = str(e).splitlines()[0] if str(e) else ""
                msg = f"{type(e).__name__}{': ' + text if text else ''}"
            os.write(w, msg.encode("utf-8", "replace")[:4000])
        except BaseException:  # noqa: BLE001
            code = 1
        finally:
            os._exit(code)
    os.close(w)
    deadline = time.monotonic() + timeout
    status = None
    try:
        while True:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            if time.monotonic() > deadline:
                os.kill(pid, 9)
                os.waitpid(pid, 0)
                return f"reading it did not finish in {timeout:g} s (a damaged file?)"
            time.sleep(0.002)
        chunks = []
        while True:
            chunk = os.read(r, 4096)
            if not chunk:
                break
            chunks.append(chunk)
    finally:
        os.close(r)
    if os.WIFSIGNALED(status):
        return f"reading it crashed (signal {os.WTERMSIG(status)}: a damaged file?)"
    msg = b"".join(chunks).decode("utf-8", "replace")
    return msg or None
