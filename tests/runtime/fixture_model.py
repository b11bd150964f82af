"""A small, complete schema-v1 model file for the runtime tests (written with h5py only).

Surface: an ellipsoid cap with a nose bump, x in [-70, 70] mm across the columns
(col 0 = -x, the subject's right), y from +80 (row 0, forehead) to -80 mm (last row, chin),
z towards the camera. Faces (k, k+W, k+1) and (k+1, k+W, k+W+1) for k = row * W + col point +z.
"""
from __future__ import annotations

import json

import h5py
import numpy as np

# approximate iBUG-68 positions in (u, v); contour 0..16 except the chin (8) is unavailable


def ibug68_uv() -> np.ndarray:
    pts = []
    for i in range(17):  # jaw: U-shape from the subject's right ear to the left ear
        a = np.pi * (1 - i / 16.0)
        pts.append((0.5 + 0.42 * np.cos(a), 0.5 + 0.42 * np.sin(a)))
    for i in range(5):  # right brow (image left)
        pts.append((0.22 + 0.05 * i, 0.30 - 0.02 * np.sin(np.pi * i / 4)))
    for i in range(5):  # left brow
        pts.append((0.58 + 0.05 * i, 0.30 - 0.02 * np.sin(np.pi * i / 4)))
    for i in range(4):  # nose bridge
        pts.append((0.5, 0.38 + 0.05 * i))
    for i in range(5):  # nose base
        pts.append((0.42 + 0.04 * i, 0.60 + 0.01 * abs(i - 2)))
    for cx in (0.32, 0.68):  # eyes, 6 points each
        for a in np.linspace(np.pi, -np.pi + np.pi / 3, 6):
            pts.append((cx + 0.06 * np.cos(a), 0.40 - 0.02 * np.sin(a)))
    for a in np.linspace(np.pi, -np.pi + np.pi / 6, 12):  # outer lip
        pts.append((0.5 + 0.12 * np.cos(a), 0.74 - 0.05 * np.sin(a)))
    for a in np.linspace(np.pi, -np.pi + np.pi / 4, 8):  # inner lip
        pts.append((0.5 + 0.08 * np.cos(a), 0.74 - 0.02 * np.sin(a)))
    uv = np.asarray(pts, np.float32)
    assert uv.shape == (68, 2)
    return uv


def grid_faces(height: int, width: int) -> np.ndarray:
    r, c = np.meshgrid(np.arange(height - 1), np.arange(width - 1), indexing="ij")
    k = (r * width + c).reshape(-1)
    t1 = np.stack([k, k + width, k + 1], -1)
    t2 = np.stack([k + 1, k + width, k + width + 1], -1)
    return np.concatenate([t1, t2]).astype(np.int32)


def fixture_surface(height: int, width: int, n_basis: int):
    u = np.linspace(0, 1, width)
    v = np.linspace(0, 1, height)
    U, V = np.meshgrid(u, v)  # (H, W)
    x = -70.0 + 140.0 * U
    y = 80.0 - 160.0 * V
    z = 60.0 * np.sqrt(np.clip(1 - (x / 95.0) ** 2 - (y / 115.0) ** 2, 0, None))
    z = z + 25.0 * np.exp(-(x ** 2 / (2 * 10.0 ** 2) + (y + 5.0) ** 2 / (2 * 18.0 ** 2)))
    mean = np.stack([x, y, z], -1)
    mean[..., 1:] -= mean[..., 1:].reshape(-1, 2).mean(0)
    basis = np.zeros((n_basis, height, width, 3))
    for d in range(n_basis):
        fu, fv = d // 3 + 1, (d % 2) + 1
        pattern = np.cos(np.pi * fu * (U - 0.5)) * np.cos(np.pi * fv * (V - 0.5) + 0.3 * d)
        basis[d, ..., d % 3] = 4.0 * pattern
    return mean.astype(np.float32), basis.astype(np.float32)


def write_fixture_model(path, height: int = 32, width: int = 32, n_basis: int = 4,
                        format_name: str = "mmstn-geometry-image", format_version=1):
    """Write a small schema-v1 file at ``path`` and return ``path``."""
    mean, basis = fixture_surface(height, width, n_basis)
    faces = grid_faces(height, width)
    n_id = (n_basis + 1) // 2
    names = [f"id{d:02d}" for d in range(n_id)] + [f"exp{d:02d}" for d in range(n_basis - n_id)]
    str_dt = h5py.string_dtype("utf-8")
    uv68 = ibug68_uv()
    avail68 = np.ones(68, np.uint8)
    avail68[[0, 1, 2, 3, 4, 5, 6, 7, 9, 10, 11, 12, 13, 14, 15, 16]] = 0
    aflw = [17, 19, 21, 22, 24, 26, 36, 39, 27, 42, 45, 31, 30, 35, 48, 51, 54, 57, 8, 0, 16]
    with h5py.File(path, "w") as f:
        f.attrs["format"] = format_name
        f.attrs["format_version"] = format_version
        f.attrs["units"] = "mm"
        f.attrs["height"] = height
        f.attrs["width"] = width
        f.attrs["n_identity"] = n_id
        f.attrs["n_expression"] = n_basis - n_id
        f.attrs["source"] = "fixture"
        f.attrs["provenance"] = json.dumps({"tool": "tests/runtime/fixture_model.py",
                                            "parameters": {"height": height, "width": width,
                                                           "n_basis": n_basis}, "inputs": []})
        f["mean"] = mean
        f["basis"] = basis
        f.create_dataset("basis_names", data=np.array(names, dtype=object), dtype=str_dt)
        f["faces"] = faces
        f["valid"] = np.ones((height, width), np.uint8)
        g = f.create_group("landmarks/ibug68")
        g.create_dataset("names", data=np.array([f"p{i:02d}" for i in range(68)], dtype=object),
                         dtype=str_dt)
        g["uv"] = uv68
        g["available"] = avail68
        g = f.create_group("landmarks/aflw21")
        g.create_dataset("names", data=np.array([f"a{i:02d}" for i in range(21)], dtype=object),
                         dtype=str_dt)
        g["uv"] = uv68[aflw]
        g["available"] = avail68[aflw]
        s = f.create_group("source")
        s["vertices"] = mean.reshape(-1, 3)
        s["faces"] = faces
        U, V = np.meshgrid(np.linspace(0, 1, width), np.linspace(0, 1, height))
        s["uv"] = np.stack([U, V], -1).reshape(-1, 2).astype(np.float32)
    return path
