"""``mmstn-assets``: a thin click shell over the pipeline. Library errors become one-line
``Error: <file>: <problem>`` messages with exit status 1; outputs are written atomically."""

from __future__ import annotations

import json
import math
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
        click.option("--source", type=click.Choice(["sfm", "generic", "bfm2009", "bfm2017"]), default="sfm", show_default=True, help="Source model format."),
        click.option("--folder", type=click.Path(file_okay=False, path_type=Path), help="SFM folder (default: the sfm data recipe)."),
        click.option("--mesh", type=_PATH_IN, help="Generic source: mean mesh (OBJ/PLY/OFF/STL, mm)."),
        click.option("--basis", type=_PATH_IN, help="Generic source: basis .npz (see docs/model-format.md)."),
        click.option("--bfm", type=_PATH_IN, help="bfm2009: 01_MorphableModel.mat; bfm2017: model2017-1_*.h5 (default: the data recipe)."),
        click.option("--expressions", type=_PATH_IN, help="bfm2009: Model_Expression.mat (3DDFA) or Exp_Pca.bin (Deep3DFaceRecon, std_exp.txt beside it)."),
        click.option("--expression-format", type=click.Choice(["3ddfa", "deep3dface"]), help="Format of --expressions (default: from its suffix)."),
        click.option("--expression-scale", type=click.Choice(["as-is", "sigma"]), help="Expression columns as stored (3DDFA default, as the original) or times their standard deviation (Deep3DFaceRecon default)."),
        click.option("--expression-map", type=_PATH_IN, help="bfm2009: map_tddfa_to_basel.mat (default: the 3dmmasstn recipe's)."),
        click.option("--uv", "uv", metavar="FILE|paper", help="Use this embedding instead of computing one: 'paper' (BFM_UV.mat), a .mat with UV, or a .npy (u, v)."),
        click.option("--n-identity", type=click.IntRange(0), default=5, show_default=True, help="Identity components kept."),
        click.option("--n-expression", type=click.IntRange(0), default=5, show_default=True, help="Expression components kept."),
        click.option("--quiet", is_flag=True, help="No progress bar."),
    ]
    for option in reversed(options):
        command = option(command)
    return command


_READER_OPTIONS = {
    "sfm": ("folder",),
    "generic": ("mesh", "basis"),
    "bfm2009": ("bfm", "expressions", "expression_format", "expression_scale", "expression_map"),
    "bfm2017": ("bfm", "expressions"),
}


def _source_kwargs(options: dict) -> dict:
    """The reader's keyword arguments, plus ``uv``, from the parsed source options."""
    kwargs = {key: options[key] for key in _READER_OPTIONS[options["source"]]}
    kwargs["uv"] = options["uv"]
    return kwargs


class _Errors:
    """Turn AssetError, data recipe errors and OS errors (unwritable output) into one-line click errors."""

    def __enter__(self):
        return self

    def __exit__(self, kind, value, _tb):
        if value is None:
            return False
        if isinstance(value, AssetError) or type(value).__name__ == "RecipeError":
            raise click.ClickException(str(value)) from None
        if isinstance(value, OSError):
            where = value.filename if value.filename is not None else "output"
            raise click.ClickException(f"{where}: {value.strerror or value}") from None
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
def flatten(out, **options):
    """Source model -> merged, hole-closed, centred model and its symmetric embedding.

    \b
    Example:
      mmstn-assets flatten --source sfm -o build/embedding-sfm.h5
      mmstn-assets flatten --source generic --mesh mean.ply --basis basis.npz -o emb.h5
      mmstn-assets flatten --source bfm2009 --bfm 01_MorphableModel.mat --uv paper -o emb.h5
    """
    with _Errors():
        prepared = pipeline.run_prepare(options["source"], options["n_identity"], options["n_expression"], not options["quiet"], **_source_kwargs(options))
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
def build(size, out, **options):
    """All stages: source -> model file.

    \b
    Example:
      mmstn-assets build --source sfm --size 224 -o build/model.h5
      mmstn-assets build --source bfm2009 --bfm 01_MorphableModel.mat --expressions Model_Expression.mat --uv paper -o model.h5
      mmstn-assets build --source bfm2017 --bfm model2017-1_bfm_nomouth.h5 -o model.h5
    """
    with _Errors():
        start = time.perf_counter()
        image, timings = pipeline.build(options["source"], out, size, options["n_identity"], options["n_expression"], not options["quiet"], **_source_kwargs(options))
    stages = ", ".join(f"{k} {v:.2f} s" for k, v in timings.items())
    click.echo(f"wrote {out} in {time.perf_counter() - start:.2f} s ({stages})")


@main.command("import-matlab")
@click.argument("model_mat", type=_PATH_IN)
@click.option("-o", "--out", type=_PATH_OUT, required=True, help="Model file to write (.h5).")
@click.option("--landmarks", "landmark_files", multiple=True, metavar="NAME=FILE.anl",
              help="Landmark set as 1-based grid vertex indices (repeatable), e.g. aflw21=Landmarks21_112.anl.")
@click.option("--n-expression", type=click.IntRange(0), default=0, show_default=True, help="How many of the last shapePC columns are expressions (the paper's model: 5).")
def import_matlab(model_mat, out, landmark_files, n_expression):
    """The original code's model.mat (resampleModel.m) -> model file (schema v1).

    \b
    Example:
      mmstn-assets import-matlab model.mat -o model.h5 --n-expression 5 --landmarks aflw21=Landmarks21_112.anl
    """
    from . import matlab

    landmarks = {}
    for item in landmark_files:
        name, sep, file = item.partition("=")
        if not sep or not name or not file:
            raise click.BadParameter(f"expected NAME=FILE.anl, got {item!r}", param_hint="--landmarks")
        landmarks[name] = Path(file)
    with _Errors():
        image = matlab.import_model(model_mat, landmarks, n_expression)
        geometry_image.write_model(out, image)
    click.echo(f"wrote {out}: {image.height}x{image.width} grid, {image.n_identity} identity + {image.n_expression} expression components, "
               f"landmark sets: {', '.join(image.landmarks) or 'none'}")


@main.command("export-matlab")
@click.argument("model", type=_PATH_IN)
@click.option("-o", "--out", type=_PATH_OUT, required=True, help="model.mat to write (MATLAB v5).")
@click.option("--landmarks-dir", type=click.Path(file_okay=False, path_type=Path), help="Also write each landmark set as an .anl of 1-based grid vertices here.")
def export_matlab(model, out, landmarks_dir):
    """Model file -> the original code's model.mat (nverts, shapeMU, shapePC, faces).

    \b
    Example:
      mmstn-assets export-matlab build/model.h5 -o model.mat --landmarks-dir build/landmarks
    """
    from . import matlab

    with _Errors():
        written = matlab.export_model(geometry_image.read_model(model), out, landmarks_dir)
    for path in written:
        click.echo(str(path))


def _summary_lines(path, image, problems, checksum="ok", recomputed=None, disagree=()) -> list[str]:
    """The text summary. ``recomputed``: the figures recomputed from the file's arrays
    (quality.RECOMPUTED), shown instead of the stored ones; the rest is labelled "stored"."""
    q = image.quality if isinstance(image.quality, dict) else {}
    r = recomputed or {}
    lines = [
        f"{path}: {image.source} geometry image {image.height}x{image.width}, "
        f"{image.n_identity} identity + {image.n_expression} expression components",
        f"  schema v{geometry_image.FORMAT_VERSION}: " + ("valid" if not problems else "; ".join(problems))
        + (", checksum verified" if checksum == "ok" else f", {checksum} (written before checksums)"),
        "  landmark sets: " + ", ".join(f"{n} ({int(s.available.sum())}/{len(s.names)} available)" for n, s in image.landmarks.items()),
    ]
    for name, curves in image.contours.items():
        lines.append(f"  jaw contour {name}: {len(curves.point)} curves of {int(curves.count.min())}-{int(curves.count.max())} grid nodes "
                     f"(the runtime picks the outermost visible node per pose)")
    try:  # stored figures are free-form in foreign files: show what has the expected form
        if "flipped_triangles" in q and "grid_coverage" in q:
            lines.append(f"  flipped triangles {int(q['flipped_triangles'])}, grid coverage "
                         f"{100 * float(q['grid_coverage']):.2f} % (stored)")
    except (TypeError, ValueError):
        pass
    if r:
        lines.append(f"  valid {100 * r['valid_fraction']:.2f} % (hole {100 * r['hole_fraction']:.2f} %), NaN {r['nan_values']} (recomputed)")
        m = r["mirror_error_mm"]
        lines.append(f"  mirror error mm: median {m['p50']:.3f}, p95 {m['p95']:.3f}, max {m['max']:.3f} (recomputed)")
        if "cell_area_ratio" in r:
            a = r["cell_area_ratio"]
            lines.append(f"  cell area ratio: min {a['min']:.3f}, p1 {a['p1']:.3f}, p5 {a['p5']:.3f}, p95 {a['p95']:.3f}, "
                         f"max {a['max']:.3f} (recomputed)")
    try:
        for name, errors in (q.get("landmark_error_mm") or {}).items():
            lines.append(f"  landmarks {name} vs source vertices mm: mean {float(errors['mean']):.3f}, "
                         f"max {float(errors['max']):.3f} (stored)")
        flat = q.get("flatten") or {}
        if flat:
            lines.append(f"  embedding: {flat['weights']} weights, {flat['mirror_mode']}, holes closed {flat['holes_closed']} (stored)")
    except (TypeError, ValueError, KeyError, AttributeError):
        pass
    if disagree:
        lines.append("  the stored quality disagrees with the file's arrays (shown: recomputed): " + "; ".join(disagree))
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
    checksum = geometry_image.file_checksum_state(model)
    from . import quality as figures

    recomputed = figures.recompute(image.mean, image.valid)
    disagree = figures.disagreements(image.quality, recomputed)
    if as_json:
        click.echo(json.dumps({
            "path": str(model), "valid": True, "checksum": checksum, "source": image.source, "height": image.height, "width": image.width,
            "n_identity": image.n_identity, "n_expression": image.n_expression, "basis_names": image.basis_names,
            "landmark_sets": {n: {"count": len(s.names), "available": int(s.available.sum()),
                                  **({"contour_curves": len(image.contours[n].point)} if n in image.contours else {})}
                              for n, s in image.landmarks.items()},
            "quality": {**image.quality, **recomputed}, "quality_recomputed": sorted(recomputed),
            "quality_stored_disagrees": disagree, "provenance": image.provenance,
        }, indent=2, sort_keys=True))
    else:
        click.echo("\n".join(_summary_lines(model, image, problems, checksum, recomputed, disagree)))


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

    if not math.isfinite(sigma) or sigma <= 0:
        raise click.BadParameter(f"must be a positive finite number, got {sigma}", param_hint="--sigma")
    with _Errors():
        image = geometry_image.read_model(model)
        if components > image.basis.shape[0]:
            raise click.BadParameter(f"the model has {image.basis.shape[0]} components, asked for {components}", param_hint="--components")
        written = pictures.write_previews(image, out_dir, sigma=sigma, components=components)
    for path in written:
        click.echo(str(path))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
