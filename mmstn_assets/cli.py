"""``mmstn-assets``: a thin click shell over the pipeline. Library errors become one-line
``Error: <file>: <problem>`` messages with exit status 1; outputs are written atomically."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import click

from . import geometry_image, pipeline, stage_file
from .errors import AssetError

_PATH_OUT = click.Path(dir_okay=False, path_type=Path)
_PATH_IN = click.Path(dir_okay=False, path_type=Path)


def _source_options(command):
    options = [
        click.option("--source", type=click.Choice(["sfm", "generic"]), default="sfm", show_default=True, help="Source model format."),
        click.option("--folder", type=click.Path(file_okay=False, path_type=Path), help="SFM folder (default: the sfm data recipe)."),
        click.option("--mesh", type=_PATH_IN, help="Generic source: mean mesh (OBJ/PLY/OFF/STL, mm)."),
        click.option("--basis", type=_PATH_IN, help="Generic source: basis .npz (see docs/model-format.md)."),
        click.option("--n-identity", type=click.IntRange(0), default=5, show_default=True, help="Identity components kept."),
        click.option("--n-expression", type=click.IntRange(0), default=5, show_default=True, help="Expression components kept."),
        click.option("--quiet", is_flag=True, help="No progress bar."),
    ]
    for option in reversed(options):
        command = option(command)
    return command


def _source_kwargs(source, folder, mesh, basis) -> dict:
    return {"folder": folder} if source == "sfm" else {"mesh": mesh, "basis": basis}


class _Errors:
    """Turn AssetError (and data recipe errors) into click errors."""

    def __enter__(self):
        return self

    def __exit__(self, kind, value, _tb):
        if value is not None and isinstance(value, AssetError) or (value is not None and type(value).__name__ == "RecipeError"):
            raise click.ClickException(str(value)) from None
        return False


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="mmstn")
def main():
    """Build 3DMM geometry-image models for the 3DMM-STN.

    \b
    Example:
      mmstn-assets build --source sfm --size 224 -o build/model.h5
      mmstn-assets inspect build/model.h5
    """


@main.command()
@click.argument("recipe")
@click.option("--dest", type=click.Path(file_okay=False, path_type=Path), help="Also copy the verified files here.")
def fetch(recipe, dest):
    """Run a data recipe: mirror, cache, or download with a sha256 check.

    \b
    Example:
      mmstn-assets fetch sfm
    """
    from data_recipes import fetch as run_fetch

    with _Errors():
        for name, path in sorted(run_fetch(recipe, dest=dest).items()):
            click.echo(f"{name}\t{path}")


@main.command()
@_source_options
@click.option("-o", "--out", type=_PATH_OUT, required=True, help="Embedding file to write (.h5).")
def flatten(source, folder, mesh, basis, n_identity, n_expression, quiet, out):
    """Source model -> merged, hole-closed, centred model and its symmetric embedding.

    \b
    Example:
      mmstn-assets flatten --source sfm -o build/embedding-sfm.h5
      mmstn-assets flatten --source generic --mesh mean.ply --basis basis.npz -o emb.h5
    """
    with _Errors():
        prepared = pipeline.run_prepare(source, n_identity, n_expression, not quiet, **_source_kwargs(source, folder, mesh, basis))
        stage_file.write_prepared(out, prepared)
    report = prepared.report
    click.echo(f"wrote {out}: {len(prepared.vertices)} vertices, {prepared.basis.shape[0]} components, "
               f"{report['weights']} weights, {report['flipped_triangles']} flipped, {report['mirror_mode']}")


@main.command()
@click.argument("embedding", type=_PATH_IN)
@click.option("--size", type=click.IntRange(pipeline.MIN_SIZE, pipeline.MAX_SIZE), default=224, show_default=True, help="Grid height = width.")
@click.option("-o", "--out", type=_PATH_OUT, required=True, help="Model file to write (.h5).")
def remesh(embedding, size, out):
    """Embedding file -> geometry-image model (HDF5 schema v1).

    \b
    Example:
      mmstn-assets remesh build/embedding-sfm.h5 --size 224 -o build/model.h5
    """
    with _Errors():
        image = pipeline.to_geometry_image(stage_file.read_prepared(embedding), size)
        geometry_image.write_model(out, image)
    click.echo(f"wrote {out}: {size}x{size} grid, {image.basis.shape[0]} components")


@main.command()
@_source_options
@click.option("--size", type=click.IntRange(pipeline.MIN_SIZE, pipeline.MAX_SIZE), default=224, show_default=True, help="Grid height = width.")
@click.option("-o", "--out", type=_PATH_OUT, required=True, help="Model file to write (.h5).")
def build(source, folder, mesh, basis, n_identity, n_expression, quiet, size, out):
    """All stages: source -> model file.

    \b
    Example:
      mmstn-assets build --source sfm --size 224 -o build/model.h5
    """
    with _Errors():
        start = time.perf_counter()
        image, timings = pipeline.build(source, out, size, n_identity, n_expression, not quiet, **_source_kwargs(source, folder, mesh, basis))
    stages = ", ".join(f"{k} {v:.2f} s" for k, v in timings.items())
    click.echo(f"wrote {out} in {time.perf_counter() - start:.2f} s ({stages})")


def _summary_lines(path, image, problems) -> list[str]:
    q = image.quality
    lines = [
        f"{path}: {image.source} geometry image {image.height}x{image.width}, "
        f"{image.n_identity} identity + {image.n_expression} expression components",
        f"  schema v{geometry_image.FORMAT_VERSION}: " + ("valid" if not problems else "; ".join(problems)),
        f"  landmark sets: " + ", ".join(f"{n} ({int(s.available.sum())}/{len(s.names)} available)" for n, s in image.landmarks.items()),
    ]
    if q:
        m, a = q["mirror_error_mm"], q["cell_area_ratio"]
        lines += [
            f"  flipped triangles {q['flipped_triangles']}, grid coverage {100 * q['grid_coverage']:.2f} %, "
            f"valid {100 * q['valid_fraction']:.2f} % (hole {100 * q['hole_fraction']:.2f} %), NaN {q['nan_values']}",
            f"  mirror error mm: median {m['p50']:.3f}, p95 {m['p95']:.3f}, max {m['max']:.3f}",
            f"  cell area ratio: min {a['min']:.3f}, p1 {a['p1']:.3f}, p5 {a['p5']:.3f}, p95 {a['p95']:.3f}, max {a['max']:.3f}",
        ]
        for name, errors in q.get("landmark_error_mm", {}).items():
            lines.append(f"  landmarks {name} vs source vertices mm: mean {errors['mean']:.3f}, max {errors['max']:.3f}")
        flat = q.get("flatten", {})
        if flat:
            lines.append(f"  embedding: {flat['weights']} weights, {flat['mirror_mode']}, holes closed {flat['holes_closed']}")
    return lines


@main.command()
@click.argument("model", type=_PATH_IN)
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def inspect(model, as_json):
    """Summary, schema validation and quality figures of a model file (exit 1 if invalid).

    \b
    Example:
      mmstn-assets inspect build/model.h5 --json
    """
    problems = geometry_image.validate_file(model)
    if problems:
        raise click.ClickException(f"{model}: {problems[0]}")
    image = geometry_image.read_model(model)
    if as_json:
        click.echo(json.dumps({
            "path": str(model), "valid": True, "source": image.source, "height": image.height, "width": image.width,
            "n_identity": image.n_identity, "n_expression": image.n_expression, "basis_names": image.basis_names,
            "landmark_sets": {n: {"count": len(s.names), "available": int(s.available.sum())} for n, s in image.landmarks.items()},
            "quality": image.quality, "provenance": image.provenance,
        }, indent=2, sort_keys=True))
    else:
        click.echo("\n".join(_summary_lines(model, image, problems)))


@main.command()
@click.argument("model", type=_PATH_IN)
@click.option("-o", "--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), required=True, help="Folder for the PNGs.")
@click.option("--sigma", type=float, default=2.0, show_default=True, help="Renders at mean ± sigma along components.")
@click.option("--components", type=click.IntRange(1), default=3, show_default=True, help="How many components to render.")
def preview(model, out_dir, sigma, components):
    """PNGs to trust a build by: embedding wireframe, geometry image, shaded renders.

    \b
    Example:
      mmstn-assets preview build/model.h5 -o build/preview
    """
    from . import preview as pictures

    with _Errors():
        image = geometry_image.read_model(model)
        written = pictures.write_previews(image, out_dir, sigma=sigma, components=components)
    for path in written:
        click.echo(str(path))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
