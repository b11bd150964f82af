"""Synthetic faces: the model rendered by ray casting (trimesh + embreex), with exact labels.

Per render ``i`` (its own generator ``numpy.random.default_rng([seed, i])``, so the result does
not depend on the order or the number of renders):
- shape ``alpha ~ N(0, I)`` (D), pose yaw U(±75°), pitch U(±30°), roll U(±20°) with
  ``R = R_z(roll) R_x(pitch) R_y(yaw)`` (yaw first, about the model's +y), scale so the model's
  width fills U(fill) of the image width, translation U(±shift) of the size about the centre;
- the DESIGN projection ``(x, y) = s [[1, 0, 0], [0, -1, 0]] R X + t``, depth ``z = s (R X)_z``;
  the transformed grid mesh is ray cast with orthographic rays along -z through every pixel
  centre (``mesh.ray.intersects_location``, first hit only), each hit coloured by the
  barycentric mix of the hit triangle's vertex colours (procedural, bilaterally symmetric
  skin-like albedo on the grid x Lambertian shading), misses by a procedural background;
- labels: theta = (r, t, log s, alpha) in image pixels, yaw/pitch/roll (degrees), the 2D
  landmarks of every landmark set of the model with their visibility (the jaw points of a model
  with contour curves, ``settings.contour``: the curve's node that the STN's marching contour
  chooses at the true theta, so available), and the exact visibility
  of the grid vertices in (u, v) at ``vis_size``: a vertex is visible where its rotated normal
  faces the camera and the first hit of the ray through it is the vertex itself (hit depth
  within ``VIS_DEPTH_MM`` of the vertex depth).

Output folder: ``images/NNNNNN.png`` and ``labels.h5`` (datasets ``images``, ``theta (N, 6+D)``,
``pose_deg (N, 3)``, ``visibility (N, Hv, Wv)`` uint8, ``landmarks/<set>/points (N, L, 2)`` (jaw on the silhouette), ``points_3d`` (jaw at the frontal
contour's fixed nodes, the 3D convention),
``visible (N, L)``, ``available (L,)``; attributes ``seed``, ``size``, ``model``, ...).
"""
from __future__ import annotations

import json
import math
import os
from typing import NamedTuple, Optional

import numpy as np
import torch
import torch.nn.functional as F

from mmstn_runtime.core.contour import JawCurves, select_nodes
from mmstn_runtime.core.geometry import matrix_to_axis_angle
from mmstn_runtime.core.model import GeometryImageModel

__all__ = ["SynthSettings", "Render", "euler_matrix", "matrix_to_euler", "skin_texture",
           "background", "render_one", "synthesize", "VIS_DEPTH_MM", "project_mesh", "cast_rays",
           "ray_unoccluded", "rasterise"]

#: depth slack of the vertex visibility ray test, mm (the grid edge of the SFM model is ~0.7 mm)
VIS_DEPTH_MM = 1.5


class SynthSettings(NamedTuple):
    size: int = 128
    vis_size: Optional[int] = None  # visibility grid side; None = the model grid
    render_size: Optional[int] = None  # grid side of the rendered mesh; None = the model grid
    max_yaw: float = 75.0
    max_pitch: float = 30.0
    max_roll: float = 20.0
    fill: tuple = (0.5, 0.7)
    shift: float = 0.06
    noise: float = 0.02
    photo_fraction: float = 0.0  # share of renders textured with a photo texture (if any are given)
    contour: bool = True  # label the jaw by the model's marching contour (when the file has one)


class Render(NamedTuple):
    image: np.ndarray  # (S, S, 3) uint8
    theta: np.ndarray  # (6 + D,)
    pose_deg: np.ndarray  # (3,) yaw, pitch, roll
    visibility: np.ndarray  # (Hv, Wv) bool
    landmarks: dict  # set -> (points (L, 2), visible (L,)); the jaw on the silhouette
    landmarks_3d: Optional[dict] = None  # set -> points (L, 2): the jaw at the frontal nodes (3D convention)


def euler_matrix(yaw, pitch, roll) -> np.ndarray:
    """``R = R_z(roll) R_x(pitch) R_y(yaw)``, radians, column vectors, right-hand rule."""
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return Rz @ Rx @ Ry


def matrix_to_euler(R: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`euler_matrix`: ``R (*, 3, 3)`` -> ``(*, 3)`` = yaw, pitch, roll (radians).

    ``R[2] = (-cos p sin y, sin p, cos p cos y)``, ``R[0, 1] = -sin r cos p``,
    ``R[1, 1] = cos r cos p``.
    """
    pitch = torch.asin(R[..., 2, 1].clamp(-1, 1))
    yaw = torch.atan2(-R[..., 2, 0], R[..., 2, 2])
    roll = torch.atan2(-R[..., 0, 1], R[..., 1, 1])
    return torch.stack([yaw, pitch, roll], -1)


def _smooth_noise(rng, shape, cells: int) -> np.ndarray:
    """Smooth random field in [-1, 1] of ``shape (H, W)``: bicubic upsampling of a coarse grid."""
    coarse = torch.from_numpy(rng.uniform(-1, 1, (1, 1, cells, cells)))
    return F.interpolate(coarse, size=shape, mode="bicubic", align_corners=True)[0, 0].numpy()


def _segment_distance(P: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Distance of points ``P (N, 2)`` to the polyline segments ``A -> B (K, 2)``; ``(N,)``."""
    AB = B - A  # (K, 2)
    AP = P[:, None] - A[None]  # (N, K, 2)
    t = np.clip((AP * AB).sum(-1) / np.maximum((AB ** 2).sum(-1), 1e-12), 0, 1)
    d = AP - t[..., None] * AB
    return np.sqrt((d ** 2).sum(-1)).min(1)


def texture_fields(height: int, width: int, uv68: Optional[np.ndarray]) -> dict:
    """The fixed geometry of the procedural texture on an ``(H, W)`` grid (computed once per
    model): distances in uv to the brows, eyes, nostrils and lips of both sides."""
    u, v = np.meshgrid(np.linspace(0, 1, width), np.linspace(0, 1, height))
    fields = {"u": u, "v": v}
    if uv68 is None:
        return fields
    P = np.stack([u.ravel(), v.ravel()], 1)
    mirrored = uv68.copy()
    mirrored[:, 0] = 1 - mirrored[:, 0]
    brow, ell, iris, lid = [], [], [], []
    for side in (uv68, mirrored):
        b = side[17:22]
        brow.append(_segment_distance(P, b[:-1], b[1:]))
        eye = side[36:42]
        c = eye.mean(0)
        rx = 0.5 * (eye[:, 0].max() - eye[:, 0].min()) * 1.05
        ry = max(0.5 * (eye[:, 1].max() - eye[:, 1].min()) * 1.3, 0.012)
        ell.append(((P[:, 0] - c[0]) / rx) ** 2 + ((P[:, 1] - c[1]) / ry) ** 2)
        iris.append(np.sqrt((P[:, 0] - c[0]) ** 2 + (P[:, 1] - c[1]) ** 2) / (ry * 1.05))
        lid.append(_segment_distance(P, eye, np.roll(eye, -1, 0)))
    from matplotlib.path import Path

    lip = uv68[48:60]
    mouth = uv68[60:68]
    fields.update(
        brow=np.minimum(*brow), eye=np.minimum(*ell), iris=np.minimum(*iris), lid=np.minimum(*lid),
        nostril=np.minimum(*[np.sqrt(((P - uv68[k]) ** 2).sum(1)) for k in (31, 35)]),
        lip_inside=Path(lip).contains_points(P).astype(float),
        lip=_segment_distance(P, lip, np.roll(lip, -1, 0)),
        mouth=_segment_distance(P, mouth, np.roll(mouth, -1, 0)))
    return fields


def skin_texture(rng, fields: dict) -> np.ndarray:
    """Procedural skin-like albedo on the grid, ``(H, W, 3)`` in [0, 1], exactly symmetric
    under the mirror ``col -> W - 1 - col``.

    Skin tone, smooth blotches and cheeks, fine noise; where ``fields`` (from
    :func:`texture_fields`) has the landmark geometry: eyebrows, eyes (sclera, iris, lids),
    nostrils, lips and a hair line painted at the model's iBUG-68 landmarks, so the texture
    carries the cues a localiser needs.
    """
    u, v = fields["u"], fields["v"]
    height, width = u.shape
    tone = rng.uniform(0.3, 1.0)
    skin = np.array([0.93, 0.72, 0.58]) * tone + rng.uniform(-0.05, 0.05, 3)
    tex = np.broadcast_to(skin, (height, width, 3)).copy()
    blotch = _smooth_noise(rng, (height, width), 6)
    tex *= (1 + 0.12 * blotch)[..., None]
    cheek = np.exp(-(((np.abs(u - 0.5) - 0.2) / 0.08) ** 2 + ((v - 0.58) / 0.08) ** 2))
    tex += rng.uniform(0.0, 0.12) * cheek[..., None] * np.array([0.6, -0.2, -0.2])
    if "brow" in fields:
        hair = np.array([0.2, 0.14, 0.1]) * rng.uniform(0.2, 1.5) + rng.uniform(0, 0.05, 3)

        def paint(mask, colour, strength=1.0):
            m = (np.clip(mask, 0, 1) * strength).reshape(height, width)[..., None]
            tex[:] = tex * (1 - m) + np.asarray(colour) * m

        paint(1 - (fields["brow"] - rng.uniform(0.008, 0.016)) / 0.006, hair, rng.uniform(0.6, 1.0))
        paint(1.0 - (fields["eye"] - 1.0) / 0.4, [0.9, 0.88, 0.85])
        paint((1.0 - fields["iris"]) / 0.15, np.array([0.3, 0.22, 0.15]) * rng.uniform(0.3, 1.2))
        paint(1 - (fields["lid"] - 0.004) / 0.004, hair * 0.7)
        paint(1 - (fields["nostril"] - 0.008) / 0.006, skin * 0.35)
        lipc = np.array([0.75, 0.35, 0.35]) * tone * rng.uniform(0.8, 1.2)
        paint(np.maximum(fields["lip_inside"], 1 - fields["lip"] / 0.006), lipc, 0.9)
        paint(1 - (fields["mouth"] - 0.002) / 0.003, lipc * 0.4)
        paint(np.clip((rng.uniform(0.05, 0.16) - v) / 0.03, 0, 1).ravel(), hair, rng.uniform(0.0, 1.0))
    tex += 0.03 * rng.standard_normal((height, width, 3))
    tex = 0.5 * (tex + tex[:, ::-1])  # exactly symmetric
    return np.clip(tex, 0, 1)


def background(rng, size: int) -> np.ndarray:
    """Procedural background ``(S, S, 3)`` in [0, 1]: a colour gradient, smooth noise and random
    rectangles and ellipses."""
    y, x = np.mgrid[0:size, 0:size] / max(size - 1, 1)
    c0, c1 = rng.uniform(0, 1, 3), rng.uniform(0, 1, 3)
    a = rng.uniform(0, 2 * np.pi)
    g = np.clip(0.5 + (np.cos(a) * (x - 0.5) + np.sin(a) * (y - 0.5)), 0, 1)[..., None]
    img = c0 * (1 - g) + c1 * g
    img += 0.15 * np.stack([_smooth_noise(rng, (size, size), int(rng.integers(3, 12)))
                            for _ in range(3)], -1)
    for _ in range(int(rng.integers(2, 10))):
        col = rng.uniform(0, 1, 3)
        cx, cy = rng.uniform(0, 1, 2)
        w, h = rng.uniform(0.05, 0.4, 2)
        if rng.uniform() < 0.5:
            m = (np.abs(x - cx) < w / 2) & (np.abs(y - cy) < h / 2)
        else:
            m = ((x - cx) / w) ** 2 + ((y - cy) / h) ** 2 < 0.25
        img[m] = col
    img += rng.uniform(0, 0.05) * rng.standard_normal(img.shape)
    return np.clip(img, 0, 1)


def _vertex_normals(V: np.ndarray, faces: np.ndarray) -> np.ndarray:
    fn = np.cross(V[faces[:, 1]] - V[faces[:, 0]], V[faces[:, 2]] - V[faces[:, 0]])
    n = np.zeros_like(V)
    for j in range(3):
        np.add.at(n, faces[:, j], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def load_photo_textures(folder, height: int, width: int) -> list:
    """Textures extracted from real photos by ``mmstn fit`` (``STEM_texture.png`` + ``STEM_mask.png``).

    Each texture is resized to the render grid ``(H, W)`` and completed by bilateral symmetry:
    where the mask hides a texel but its mirror (row, W−1−col) is visible, the mirror's colour is
    used. Returns ``[(texture (H, W, 3) float in [0, 1], known (H, W) bool), ...]``, sorted by
    name; texels unknown on both sides are filled per render with the procedural skin texture.
    """
    from PIL import Image

    from mmstn_runtime.io import read_image

    folder = os.fspath(folder)
    out = []
    for name in sorted(os.listdir(folder)):
        if not name.endswith("_texture.png"):
            continue
        mask_path = os.path.join(folder, name[: -len("_texture.png")] + "_mask.png")
        if not os.path.isfile(mask_path):
            raise ValueError(f"{mask_path}: missing (every STEM_texture.png of `mmstn fit` needs its STEM_mask.png)")
        # the one decoder (ImageReadError, a ValueError, for a bomb or a broken file)
        texture = np.asarray(read_image(os.path.join(folder, name), "RGB").image
                             .resize((width, height), Image.BILINEAR), np.float64) / 255.0
        known = np.asarray(read_image(mask_path, "L").image.resize((width, height), Image.NEAREST)) > 127
        mirrored = ~known & known[:, ::-1]
        texture = np.where(mirrored[..., None], texture[:, ::-1], texture)
        out.append((texture, known | mirrored))
    if not out:
        raise ValueError(f"{folder}: no STEM_texture.png files (run `mmstn fit ... --out {folder}` first)")
    return out


def _bilinear(grid: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of ``grid (H, W, C)`` at ``uv (L, 2)`` -> ``(L, C)``."""
    H, W = grid.shape[:2]
    col = np.clip(uv[:, 0], 0, 1) * (W - 1)
    row = np.clip(uv[:, 1], 0, 1) * (H - 1)
    c0 = np.clip(np.floor(col), 0, W - 2).astype(int)
    r0 = np.clip(np.floor(row), 0, H - 2).astype(int)
    fc, fr = (col - c0)[:, None], (row - r0)[:, None]
    return ((1 - fr) * (1 - fc) * grid[r0, c0] + (1 - fr) * fc * grid[r0, c0 + 1]
            + fr * (1 - fc) * grid[r0 + 1, c0] + fr * fc * grid[r0 + 1, c0 + 1])


class _ModelArrays:
    """The model as float64 numpy arrays on the render grid, with what every render needs
    precomputed (texture fields, the visibility grid)."""

    def __init__(self, model: GeometryImageModel, vis_size: Optional[int],
                 render_size: Optional[int] = None, photo_textures=None, contour: bool = True):
        from mmstn_runtime.learning.data.resample import grid_cell_faces, resample_model

        self.width_mm = model.width_mm()
        self.sets = {}
        rm = resample_model(model, render_size) if render_size else model
        self.grid_model = rm  # the torch model on the render grid
        self.dtype = rm.mean.dtype
        # jaw curves on the render grid: (curves, stacked float64) per set, when labelled
        self.contours = {}
        for name in model.landmark_sets:
            uv, avail = model.landmarks(name)
            curves = rm.contour(name) if contour else None
            if curves is not None:
                avail = avail.clone().index_fill_(0, curves.point.to(avail.device), True)
                self.contours[name] = (JawCurves(*(c.cpu() for c in curves)),
                                       rm.stacked_basis().detach().cpu().double())
            self.sets[name] = (uv.cpu().double().numpy(), avail.cpu().numpy())
        uv68 = self.sets["ibug68"][0] if "ibug68" in self.sets else None
        self.mean = rm.mean.detach().cpu().double().numpy()  # (H, W, 3)
        self.basis = rm.basis.detach().cpu().double().numpy()  # (D, H, W, 3)
        self.faces = rm.faces.cpu().numpy().astype(np.int64)
        self.valid = rm.valid.cpu().numpy() > 0
        self.H, self.W = self.mean.shape[:2]
        self.D = self.basis.shape[0]
        self.fields = texture_fields(self.H, self.W, uv68)
        self.photo_textures = load_photo_textures(photo_textures, self.H, self.W) if photo_textures else []
        vs = vis_size or model.height
        self.vis_size = vs
        rows = np.rint(np.linspace(0, model.height - 1, vs)).astype(int)
        cols = np.rint(np.linspace(0, model.width - 1, vs)).astype(int)
        self.vis_valid = (model.valid.cpu().numpy() > 0)[np.ix_(rows, cols)]
        self.vis_uv = np.stack(np.meshgrid(np.linspace(0, 1, vs), np.linspace(0, 1, vs)),
                               -1).reshape(-1, 2)
        # the visibility grid is the render grid itself when the sizes agree (exact for the
        # rendered mesh); otherwise its vertices are interpolated on the render grid
        self.vis_is_render = (vs, vs) == (self.H, self.W)
        vf = grid_cell_faces(np.ones((vs, vs), bool))
        m0 = _bilinear(self.mean, self.vis_uv)
        fn = np.cross(m0[vf[:, 1]] - m0[vf[:, 0]], m0[vf[:, 2]] - m0[vf[:, 0]])
        self.vis_faces = vf if fn[:, 2].sum() >= 0 else vf[:, [0, 2, 1]]


def project_mesh(X: np.ndarray, R: np.ndarray, s: float, t) -> tuple:
    """The DESIGN projection of model points ``X (N, 3)`` mm: ``(Y (N, 3) rotated mm,
    P (N, 3))`` with ``P = (s Y_x + t_x, -s Y_y + t_y, s Y_z)`` (image px, depth towards the
    camera)."""
    Y = X.reshape(-1, 3) @ R.T
    return Y, np.stack([s * Y[:, 0] + t[0], -s * Y[:, 1] + t[1], s * Y[:, 2]], 1)


def cast_rays(mesh, points: np.ndarray):
    """First hits of orthographic rays along -z through image points ``(N, 2)`` px:
    ``(locations (M, 3), ray index (M,), triangle (M,))`` (trimesh + embreex)."""
    n = len(points)
    if n == 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64)
    ztop = mesh.vertices[:, 2].max() + 10.0
    origins = np.stack([points[:, 0], points[:, 1], np.full(n, ztop)], 1).astype(np.float64)
    dirs = np.tile([0.0, 0.0, -1.0], (n, 1))
    return mesh.ray.intersects_location(origins, dirs, multiple_hits=False)


def ray_unoccluded(mesh, points: np.ndarray, slack: float) -> np.ndarray:
    """``(N,)`` bool: the first hit of the ray through each point ``(N, 3)`` (image px + depth)
    lies within ``slack`` (depth units) of the point itself, i.e. nothing is in front of it."""
    hz = np.full(len(points), -np.inf)
    hl, hr, _ = cast_rays(mesh, points[:, :2])
    hz[hr] = hl[:, 2]
    return hz <= points[:, 2] + slack


def rasterise(P: np.ndarray, faces: np.ndarray, colour: np.ndarray, height: int, width: int,
              box=None):
    """Ray cast the mesh ``P (N, 3)`` (image px + depth, :func:`project_mesh`) with vertex
    colours ``colour (N, C)`` through every pixel centre of an ``(height, width)`` image
    (only those inside ``box = (x0, y0, x1, y1)`` when given): ``(mesh, image (H, W, C)
    float64, hit (H, W) bool)``; each hit is the barycentric mix of its triangle's colours."""
    import trimesh

    mesh = trimesh.Trimesh(P, faces, process=False, validate=False)
    x0, y0, x1, y1 = (0, 0, width - 1, height - 1) if box is None else box
    x0, y0 = max(int(math.floor(x0)), 0), max(int(math.floor(y0)), 0)
    x1, y1 = min(int(math.ceil(x1)), width - 1), min(int(math.ceil(y1)), height - 1)
    img = np.zeros((height, width, colour.shape[1]))
    hit = np.zeros((height, width), bool)
    if x1 < x0 or y1 < y0:
        return mesh, img, hit
    py, px = np.mgrid[y0:y1 + 1, x0:x1 + 1]
    loc, ray, tri = cast_rays(mesh, np.stack([px.ravel(), py.ravel()], 1).astype(np.float64))
    if len(ray):
        bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], loc)
        rows, cols = py.ravel()[ray], px.ravel()[ray]
        img[rows, cols] = (np.clip(bary, 0, 1)[..., None] * colour[faces[tri]]).sum(1)
        hit[rows, cols] = True
    return mesh, img, hit


def render_one(arrays: _ModelArrays, rng, settings: SynthSettings,
               fixed: Optional[dict] = None) -> Render:
    """One synthetic face (see the module docstring).

    ``fixed`` overrides drawn values after all draws (so the rest of the render is unchanged):
    ``alpha (D,)``, ``yaw``, ``pitch``, ``roll`` (degrees), ``s`` (px / mm), ``t (2,)`` px,
    ``light (3,)`` (unit, rotated frame), ``background (S, S, 3)`` in [0, 1].
    """
    S = settings.size
    A = arrays
    alpha = rng.standard_normal(A.D)
    yaw, pitch, roll = (rng.uniform(-settings.max_yaw, settings.max_yaw),
                        rng.uniform(-settings.max_pitch, settings.max_pitch),
                        rng.uniform(-settings.max_roll, settings.max_roll))
    R = euler_matrix(*np.radians([yaw, pitch, roll]))
    s = rng.uniform(*settings.fill) * S / A.width_mm
    t = (S - 1) / 2.0 + rng.uniform(-settings.shift, settings.shift, 2) * S
    albedo = skin_texture(rng, A.fields).reshape(-1, 3)
    if A.photo_textures and rng.uniform() < settings.photo_fraction:  # no draw without photos
        photo, known = A.photo_textures[int(rng.integers(len(A.photo_textures)))]
        albedo = np.where(known.reshape(-1, 1), photo.reshape(-1, 3), albedo)
    light = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.3, 0.6), 1.0])
    light /= np.linalg.norm(light)
    ambient = rng.uniform(0.35, 0.65)
    bg = background(rng, S)
    noise = rng.uniform(0, settings.noise)
    noise_img = rng.standard_normal((S, S, 3))
    if fixed:
        alpha = np.asarray(fixed.get("alpha", alpha), np.float64)
        yaw, pitch, roll = (fixed.get("yaw", yaw), fixed.get("pitch", pitch), fixed.get("roll", roll))
        R = euler_matrix(*np.radians([yaw, pitch, roll]))
        s = float(fixed.get("s", s))
        t = np.asarray(fixed.get("t", t), np.float64)
        light = np.asarray(fixed.get("light", light), np.float64)
        bg = np.asarray(fixed.get("background", bg), np.float64)

    X = A.mean + np.tensordot(alpha, A.basis, axes=1)  # (H, W, 3)
    Y, P = project_mesh(X, R, s, t)  # rotated mm; image frame
    normals = _vertex_normals(Y, A.faces)  # rotated frame; +z towards the camera
    shade = ambient + (1 - ambient) * np.clip(normals @ light, 0, None)
    colour = np.clip(albedo * shade[:, None], 0, 1)
    # --- the image: one orthographic ray per pixel centre, along -z
    mesh, face_img, hit = rasterise(P, A.faces, colour, S, S)
    img = np.where(hit[..., None], face_img, bg)
    img = img + noise * noise_img
    image = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)

    # --- exact visibility of the vertices of the visibility grid
    def ray_visible(pts_img, front):
        return front & ray_unoccluded(mesh, pts_img, VIS_DEPTH_MM * s)

    if A.vis_is_render:
        Yv, Pv, nv = Y, P, normals
    else:
        Yv = _bilinear(X, A.vis_uv) @ R.T  # (Nv, 3)
        Pv = np.stack([s * Yv[:, 0] + t[0], -s * Yv[:, 1] + t[1], s * Yv[:, 2]], 1)
        nv = _vertex_normals(Yv, A.vis_faces)
    vis = ray_visible(Pv, nv[:, 2] > 0).reshape(A.vis_size, A.vis_size) & A.vis_valid

    r = matrix_to_axis_angle(torch.from_numpy(R)[None])[0].numpy()
    theta = np.concatenate([r, t, [math.log(s)], alpha])
    lms, lms_3d = {}, {}
    Ng = normals.reshape(A.H, A.W, 3)
    for name, (uv, avail) in A.sets.items():
        Xl = _bilinear(X, uv) @ R.T
        Pl = np.stack([s * Xl[:, 0] + t[0], -s * Xl[:, 1] + t[1], s * Xl[:, 2]], 1)
        front = _bilinear(Ng, uv)[:, 2] > 0
        points, visible = Pl[:, :2].copy(), ray_visible(Pl, front) & avail
        if name in A.contours:  # the jaw: the marching contour's node at this pose (grid vertex)
            curves, stacked = A.contours[name]
            nodes = select_nodes(torch.from_numpy(theta)[None], stacked, curves)[0].numpy()
            k = curves.point.numpy()
            points_3d = points.copy()
            points_3d[k] = P[curves.frontal.numpy(), :2]  # fixed surface points, hidden or not
            points[k] = P[nodes, :2]
            visible[k] = ray_visible(P[nodes], normals[nodes, 2] > 0)
        else:
            points_3d = points.copy()
        lms[name] = (points, visible)
        lms_3d[name] = points_3d
    return Render(image, theta, np.array([yaw, pitch, roll]), vis, lms, lms_3d)


#: the largest render side, px (a 1024 px render is 3 MB; the renders are face crops)
MAX_SIZE = 1024


def _check_output(out_dir: str, overwrite: bool) -> None:
    """Refuse ``out_dir`` when it is a file, or a folder with entries and not ``overwrite``
    (renders of another run would stay beside the new ones and be read as part of it)."""
    if os.path.lexists(out_dir) and not os.path.isdir(out_dir):
        raise ValueError(f"{out_dir}: exists and is not a folder")
    if os.path.isdir(out_dir) and os.listdir(out_dir) and not overwrite:
        raise ValueError(f"{out_dir}: holds files already (a data set?); give --overwrite to "
                         f"replace it, or another folder")


def _publish(work: str, out_dir: str, overwrite: bool) -> None:
    """Rename the finished folder ``work`` to ``out_dir`` (absent or empty: one rename; with
    ``overwrite`` an old folder is renamed aside first, then removed). Another run that filled
    ``out_dir`` meanwhile makes the rename fail: nothing of the two runs is mixed."""
    import shutil

    old = None
    if overwrite and os.path.isdir(out_dir) and os.listdir(out_dir):
        old = f"{work}.old"
        os.rename(out_dir, old)
    try:
        os.rename(work, out_dir)
    except OSError as e:
        if old is not None and not os.path.exists(out_dir):
            os.rename(old, out_dir)
        raise ValueError(f"{out_dir}: filled by another writer during this run ({e.strerror}); "
                         f"nothing written there") from None
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def synthesize(model: GeometryImageModel, n: int, out_dir, seed: int = 0,
               settings: SynthSettings = SynthSettings(), progress: bool = True,
               start: int = 0, photo_textures=None, overwrite: bool = False) -> dict:
    """Render ``n`` faces into ``out_dir`` (``images/`` + ``labels.h5``); deterministic for a seed.

    ``photo_textures``: an ``mmstn fit`` output folder; ``settings.photo_fraction`` of the renders
    then wear one of its textures (see :func:`load_photo_textures`).

    The renders are written to a hidden sibling folder and renamed to ``out_dir`` when all are
    done, so ``out_dir`` holds one whole run or nothing. A non-empty ``out_dir`` is refused
    unless ``overwrite`` (then it is replaced whole).

    Returns:
        a summary dict (counts, seconds, settings).

    Raises:
        ValueError: a bad count or size, a non-empty ``out_dir`` without ``overwrite``, an
        unreadable photo texture; nothing is written then.
    """
    import contextlib
    import shutil
    import tempfile

    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not 8 <= settings.size <= MAX_SIZE:
        raise ValueError(f"size must be 8 to {MAX_SIZE} pixels, got {settings.size}")
    out_dir = os.fspath(out_dir)
    _check_output(out_dir, overwrite)
    parent = os.path.dirname(os.path.abspath(out_dir))
    created = not os.path.isdir(out_dir)
    os.makedirs(out_dir, exist_ok=True)  # empty until the rename (a path below a file fails here)
    work = tempfile.mkdtemp(prefix=f".{os.path.basename(os.path.abspath(out_dir))}.", suffix=".tmp",
                            dir=parent)
    try:
        info = _render_into(model, n, work, seed, settings, progress, start, photo_textures)
        os.chmod(work, 0o777 & ~_umask())  # mkdtemp's 0700 -> what os.makedirs would give
        _publish(work, out_dir, overwrite)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        if created:
            with contextlib.suppress(OSError):  # only if still empty (never another run's files)
                os.rmdir(out_dir)
        raise
    return info


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _render_into(model: GeometryImageModel, n: int, out_dir: str, seed: int,
                 settings: SynthSettings, progress: bool, start: int, photo_textures) -> dict:
    """:func:`synthesize`'s work, in the (temporary) folder ``out_dir``."""
    import time

    import h5py
    from PIL import Image
    from tqdm import tqdm

    os.makedirs(os.path.join(out_dir, "images"), exist_ok=True)
    A = _ModelArrays(model, settings.vis_size, settings.render_size, photo_textures, settings.contour)
    names, thetas, poses, vis = [], [], [], []
    lms = {k: ([], [], []) for k in A.sets}
    t0 = time.perf_counter()
    for i in tqdm(range(start, start + n), desc="synth", unit="img", disable=not progress):
        rng = np.random.default_rng([seed, i])
        r = render_one(A, rng, settings)
        name = f"{i:06d}.png"
        Image.fromarray(r.image).save(os.path.join(out_dir, "images", name))
        names.append(name)
        thetas.append(r.theta)
        poses.append(r.pose_deg)
        vis.append(r.visibility)
        for k, (p, v) in r.landmarks.items():
            lms[k][0].append(p)
            lms[k][1].append(v)
            lms[k][2].append(r.landmarks_3d[k])
    seconds = time.perf_counter() - t0
    tmp = os.path.join(out_dir, "labels.h5.tmp")
    with h5py.File(tmp, "w", track_order=False) as f:
        kw = dict(track_times=False)
        f.create_dataset("images", data=np.array(names, dtype=h5py.string_dtype()), **kw)
        f.create_dataset("theta", data=np.stack(thetas), **kw)
        f.create_dataset("pose_deg", data=np.stack(poses), **kw)
        f.create_dataset("visibility", data=np.stack(vis).astype(np.uint8), compression="gzip",
                         chunks=(1, A.vis_size, A.vis_size), **kw)
        for k, (p, v, p3) in lms.items():
            g = f.create_group(f"landmarks/{k}")
            g.create_dataset("points", data=np.stack(p), **kw)
            g.create_dataset("points_3d", data=np.stack(p3), **kw)
            g.create_dataset("visible", data=np.stack(v).astype(np.uint8), **kw)
            g.create_dataset("available", data=A.sets[k][1].astype(np.uint8), **kw)
        f.attrs["format"] = "mmstn-synthetic"
        f.attrs["seed"] = seed
        f.attrs["size"] = settings.size
        f.attrs["vis_size"] = A.vis_size
        f.attrs["render_size"] = A.H
        f.attrs["model"] = os.path.basename(getattr(model, "path", "") or "")
        f.attrs["settings"] = json.dumps(settings._asdict())
        f.attrs["euler"] = "R = Rz(roll) Rx(pitch) Ry(yaw); pose_deg = yaw, pitch, roll"
    os.replace(tmp, os.path.join(out_dir, "labels.h5"))
    return {"n": n, "seconds": seconds, "per_image_ms": 1000 * seconds / n,
            "size": settings.size, "vis_size": A.vis_size, "seed": seed}
