"""PNG previews of a model file: the uv embedding, the mean geometry image, shaded renders.

Renders are orthographic and frontal (camera on +z), made by casting one ray per pixel with
trimesh (embree when embreex is installed) and Lambert-shading the hit triangles.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mmstn_format.atomic import atomic_path
from .geometry_image import GeometryImage


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as temporary:
        fig.savefig(temporary, format="png", dpi=110, bbox_inches="tight")
    return path


def area_distortion(vertices: np.ndarray, uv: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(M,)`` log2 of (uv area share / 3D area share) per triangle: 0 = no area distortion."""
    def areas(points):
        a, b, c = (points[faces[:, k]] for k in range(3))
        if points.shape[1] == 2:
            return 0.5 * np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)

    uv_area, mesh_area = areas(uv), areas(vertices)
    ratio = (uv_area / uv_area.sum()) / np.maximum(mesh_area / mesh_area.sum(), 1e-30)
    return np.log2(np.maximum(ratio, 1e-12))


def plot_embedding(image: GeometryImage, path: Path) -> Path:
    """``source/uv`` as a wireframe coloured by log2 area distortion, midline and landmarks on it."""
    plt = _figure()
    uv, faces = image.source_uv.astype(float), image.source_faces
    distortion = area_distortion(image.source_vertices.astype(float), uv, faces)
    limit = max(1.0, float(np.percentile(np.abs(distortion), 99)))
    fig, ax = plt.subplots(figsize=(7, 7))
    shown = ax.tripcolor(uv[:, 0], uv[:, 1], faces, facecolors=distortion, cmap="coolwarm", vmin=-limit, vmax=limit, edgecolors="k", linewidth=0.1)
    ax.axvline(0.5, color="g", lw=0.8)
    for name, marks in image.landmarks.items():
        p = marks.uv[marks.available]
        ax.plot(p[:, 0], p[:, 1], ".", ms=4, label=name)
    ax.set_xlim(0, 1), ax.set_ylim(1, 0), ax.set_aspect("equal")
    ax.set_xlabel("u (0 = subject's right)"), ax.set_ylabel("v (0 = forehead)")
    ax.set_title("symmetric Tutte embedding, colour: log2 area distortion")
    if image.landmarks:
        ax.legend(loc="lower right", fontsize=7)
    fig.colorbar(shown, ax=ax, shrink=0.8)
    out = _save(fig, path)
    plt.close(fig)
    return out


def plot_geometry_image(image: GeometryImage, path: Path) -> Path:
    """The mean ``(H, W, 3)`` as RGB, ``valid``, the mirror-error map (mm) and the cell-area map."""
    plt = _figure()
    mean = image.mean.astype(float)
    lo, hi = mean.reshape(-1, 3).min(0), mean.reshape(-1, 3).max(0)
    rgb = (mean - lo) / np.maximum(hi - lo, 1e-9)
    from .quality import cell_area_ratio, mirror_error

    fig, axes = plt.subplots(1, 4, figsize=(20, 5))
    axes[0].imshow(rgb, interpolation="nearest")
    axes[0].set_title("mean geometry image (x, y, z → R, G, B)")
    axes[1].imshow(image.valid, cmap="viridis", vmin=0, vmax=2, interpolation="nearest")
    axes[1].set_title("valid (1 surface, 2 closed hole)")
    shown = axes[2].imshow(mirror_error(mean), cmap="magma", interpolation="nearest")
    axes[2].set_title("mirror error of the mean (mm)")
    fig.colorbar(shown, ax=axes[2], shrink=0.8)
    shown = axes[3].imshow(np.log2(cell_area_ratio(mean)), cmap="coolwarm", vmin=-2, vmax=2, interpolation="nearest")
    axes[3].set_title("log2 cell area / mean cell area")
    fig.colorbar(shown, ax=axes[3], shrink=0.8)
    for ax in axes:
        ax.set_xlabel("column (0 = subject's right)"), ax.set_ylabel("row (0 = forehead)")
    out = _save(fig, path)
    plt.close(fig)
    return out


def render_shaded(points: np.ndarray, faces: np.ndarray, resolution: int = 256, bounds=None) -> np.ndarray:
    """Frontal orthographic Lambert render ``(R, R)`` in [0, 1] (NaN background) of a mesh.

    ``points (N, 3)`` mm; ``bounds`` = (xmin, xmax, ymin, ymax) to share a frame between renders.
    """
    import trimesh

    mesh = trimesh.Trimesh(points, faces, process=False)
    if bounds is None:
        bounds = (points[:, 0].min(), points[:, 0].max(), points[:, 1].min(), points[:, 1].max())
    xmin, xmax, ymin, ymax = bounds
    span = max(xmax - xmin, ymax - ymin) * 1.05
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    xs = cx + (np.arange(resolution) + 0.5 - resolution / 2) * span / resolution
    ys = cy - (np.arange(resolution) + 0.5 - resolution / 2) * span / resolution
    gx, gy = np.meshgrid(xs, ys)
    origins = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, points[:, 2].max() + 100.0)])
    directions = np.tile([0.0, 0.0, -1.0], (len(origins), 1))
    triangles = mesh.ray.intersects_first(origins, directions)
    shade = np.full(len(origins), np.nan)
    hit = triangles >= 0
    normals = mesh.face_normals[triangles[hit]]
    light = np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0])
    shade[hit] = 0.15 + 0.85 * np.clip(np.abs(normals @ light), 0, 1)
    return shade.reshape(resolution, resolution)


def plot_renders(image: GeometryImage, path: Path, sigma: float = 2.0, components: int = 3) -> Path:
    """Shaded frontal renders of the mean and of mean ± sigma along the first identity and expression components."""
    plt = _figure()
    faces = image.faces.astype(np.int64)
    mean = image.mean.reshape(-1, 3).astype(float)
    count = min(components, image.basis.shape[0])
    chosen = list(range(min(count, image.n_identity))) + list(range(image.n_identity, image.n_identity + min(count, image.n_expression)))
    xmin, xmax, ymin, ymax = mean[:, 0].min(), mean[:, 0].max(), mean[:, 1].min(), mean[:, 1].max()
    pad = 0.15 * (xmax - xmin)
    bounds = (xmin - pad, xmax + pad, ymin - pad, ymax + pad)
    from tqdm.auto import tqdm

    fig, axes = plt.subplots(len(chosen) + 1, 3, figsize=(9, 3 * (len(chosen) + 1)), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    with tqdm(total=1 + 2 * len(chosen), desc="renders", unit="render", leave=False) as bar:
        mean_render = render_shaded(mean, faces, bounds=bounds)
        bar.update(1)
        axes[0, 1].imshow(mean_render, cmap="gray", vmin=0, vmax=1)
        axes[0, 1].set_title("mean")
        for row, k in enumerate(chosen, start=1):
            component = image.basis[k].reshape(-1, 3).astype(float)
            for col, factor in ((0, -sigma), (2, sigma)):
                axes[row, col].imshow(render_shaded(mean + factor * component, faces, bounds=bounds), cmap="gray", vmin=0, vmax=1)
                axes[row, col].set_title(f"{image.basis_names[k]} {factor:+g} σ")
                bar.update(1)
            axes[row, 1].imshow(mean_render, cmap="gray", vmin=0, vmax=1)
    out = _save(fig, path)
    plt.close(fig)
    return out


def write_previews(image: GeometryImage, out_dir, sigma: float = 2.0, components: int = 3) -> list[Path]:
    """Write ``embedding.png``, ``geometry_image.png`` and ``renders.png`` into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return [
        plot_embedding(image, out_dir / "embedding.png"),
        plot_geometry_image(image, out_dir / "geometry_image.png"),
        plot_renders(image, out_dir / "renders.png", sigma=sigma, components=components),
    ]
