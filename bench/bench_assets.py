"""Asset pipeline benchmark: time per stage, and how it grows with mesh size and grid size.

    .venv/bin/python bench/bench_assets.py [--quick] [--out bench_out/assets.json]

Everything is timed in-process with ``time.perf_counter`` (interpreter start-up and imports
excluded; one untimed warm-up build first), median over ``--repeats`` runs (3; 1 with
``--quick``). Because the machine is noisy, every build is also reported as a ratio to the
SFM 224×224 build measured in the same process.

Builds:

- ``sfm`` — the Surrey Face Model (3448 vertices) read from its eos files, grids 112, 224, 448;
- ``sfm-nohint`` — the same mesh and basis written as PLY + .npz and read through the generic
  source (so without the SFM's reference-symmetry hint), grid 224;
- ``sfm-sub1`` / ``sfm-sub2`` — the SFM midpoint-subdivided once (~14k vertices) and twice
  (~54k, BFM scale) with ``igl.upsample_matrix``; the mean and every basis component are
  subdivided with the same linear matrix, written as PLY + .npz and read through the generic
  source, grid 224.

All of these use the default embedding mode (``surface``); ``sfm/topological`` and
``sfm-sub2/both-halves`` repeat builds at 224 with prepare's other ``mirror_mode`` values
(``flatten.MODES``) for comparison (``both-halves`` is only taken on a mesh whose mirror map is
not topological; on the SFM it gives the topological embedding).

Stages (the breakdown comes from ``prepare``'s progress callback, so it times the real code
path): read source; merge; manifold check; mirror map (incl. plane fit); close holes +
Laplace extension (incl. centring, symmetrisation); flatten (midline, cut, harmonic maps,
landmarks); remesh (locate + interpolate + quality figures); write (HDF5).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

_import_start = time.perf_counter()
import igl  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402
import trimesh  # noqa: E402

from mmstn_assets import flatten, geometry_image, pipeline  # noqa: E402
from mmstn_assets.prepare import prepare  # noqa: E402

IMPORT_SECONDS = time.perf_counter() - _import_start

N_IDENTITY, N_EXPRESSION = 5, 5
BASELINE = ("sfm", 224)
TARGETS = {("sfm", 224): 3.0, ("sfm-sub2", 224): 15.0}  # seconds, whole pipeline
PREPARE_STEPS = ("merge", "topology", "symmetry", "close holes", "flatten")
STAGE_LABELS = {
    "read": "read",
    "merge": "merge",
    "topology": "manifold",
    "symmetry": "mirror map",
    "close holes": "close+extend",
    "flatten": "flatten",
    "remesh": "remesh",
    "write": "write",
}


def subdivided_model(model, levels: int):
    """Mean, faces and basis of ``model`` midpoint-subdivided ``levels`` times (one linear map)."""
    faces = np.asarray(model.faces, dtype=np.int64)
    matrix = None
    for _ in range(levels):
        step, faces = igl.upsample_matrix(faces, 0)
        matrix = step if matrix is None else step @ matrix
    if matrix is None:
        return model.vertices, faces, model.identity[:N_IDENTITY], model.expression[:N_EXPRESSION]
    matrix = matrix.tocsr()
    lift = lambda basis: np.stack([matrix @ b for b in basis])  # noqa: E731
    return matrix @ model.vertices, faces, lift(model.identity[:N_IDENTITY]), lift(model.expression[:N_EXPRESSION])


def write_generic(folder: Path, name: str, model, levels: int) -> dict:
    """PLY mean + .npz basis (sources/generic.py layout); iBUG vertices stay valid (originals first)."""
    vertices, faces, identity, expression = subdivided_model(model, levels)
    mesh_path, basis_path = folder / f"{name}.ply", folder / f"{name}.npz"
    trimesh.Trimesh(vertices=vertices, faces=faces, process=False).export(mesh_path)
    arrays = {"identity": identity, "expression": expression}
    if "ibug68" in model.landmarks:
        names, index = model.landmarks["ibug68"]
        arrays["landmarks_ibug68"] = np.asarray(index, dtype=np.int64)
        arrays["landmark_names_ibug68"] = np.asarray(names, dtype=str)
    np.savez(basis_path, **arrays)
    return {"mesh": str(mesh_path), "basis": str(basis_path)}


def timed_prepare(model, mode: str = "surface") -> tuple[object, dict]:
    marks = []
    start = time.perf_counter()
    prepared = prepare(model, N_IDENTITY, N_EXPRESSION, progress=lambda step: marks.append((step, time.perf_counter())), mirror_mode=mode)
    end = time.perf_counter()
    names = [m[0] for m in marks]
    if tuple(names) != PREPARE_STEPS:
        raise RuntimeError(f"prepare reported steps {names}, this bench expects {PREPARE_STEPS}")
    times = [m[1] for m in marks] + [end]
    stages = {name: times[i + 1] - times[i] for i, name in enumerate(names)}
    stages["prepare"] = end - start
    return prepared, stages


def run_build(source: str, sizes: tuple[int, ...], options: dict, out_dir: Path, mode: str = "surface") -> dict:
    """One repeat: read, prepare, then remesh + write at every size. Returns seconds and results."""
    start = time.perf_counter()
    model = pipeline.read_source(source, **dict(options))
    read = time.perf_counter() - start
    prepared, stages = timed_prepare(model, mode)
    stages["read"] = read
    per_size = {}
    for size in sizes:
        start = time.perf_counter()
        image = pipeline.to_geometry_image(prepared, size)
        remesh = time.perf_counter() - start
        start = time.perf_counter()
        geometry_image.write_model(out_dir / f"{source}-{size}.h5", image)
        write = time.perf_counter() - start
        per_size[size] = {"remesh": remesh, "write": write, "quality": image.quality}
    return {"stages": stages, "per_size": per_size, "model": model, "prepared": prepared}


def mode_key(description: str) -> str:
    """Short name (``flatten.MODES`` key) of the report's ``mirror_mode``; '+fallback' when surface mirroring folded."""
    for key, text in flatten.MODES.items():
        if description.startswith(text):
            return key + ("+fallback" if "would fold" in description else "")
    return description


def median(values) -> float:
    return float(statistics.median(values))


def measure(name: str, source: str, sizes, options, repeats: int, out_dir: Path, mode: str = "surface") -> list[dict]:
    runs = [run_build(source, sizes, options, out_dir, mode) for _ in range(repeats)]
    prepared, model = runs[-1]["prepared"], runs[-1]["model"]
    rows = []
    for size in sizes:
        totals = [r["stages"]["read"] + r["stages"]["prepare"] + r["per_size"][size]["remesh"] + r["per_size"][size]["write"] for r in runs]
        stages = {k: median([r["stages"][k] for r in runs]) for k in ("read", *PREPARE_STEPS, "prepare")}
        stages["remesh"] = median([r["per_size"][size]["remesh"] for r in runs])
        stages["write"] = median([r["per_size"][size]["write"] for r in runs])
        q = runs[-1]["per_size"][size]["quality"]
        rows.append({
            "build": name, "source": source, "size": size, "requested_mode": mode,
            "source_vertices": model.n_vertices, "closed_vertices": int(len(prepared.vertices)),
            "source_faces": int(len(model.faces)),
            "mirror_mode": prepared.report["mirror_mode"], "embedding_mode": mode_key(prepared.report["mirror_mode"]),
            "symmetric_topology": prepared.report["symmetric_topology"],
            "weights": prepared.report["weights"], "flipped_triangles": prepared.report["flipped_triangles"],
            "seconds": {**stages, "total": median(totals)}, "seconds_all_repeats": totals,
            "quality": {
                "mirror_error_mm": {k: q["mirror_error_mm"][k] for k in ("p50", "p95", "max")},
                "cell_area_ratio": {k: q["cell_area_ratio"][k] for k in ("min", "p5", "p95", "max")},
                "grid_coverage": q["grid_coverage"], "flipped_triangles": q["flipped_triangles"],
            },
        })
    return rows


def machine() -> dict:
    return {
        "platform": platform.platform(), "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
        "scipy": scipy.__version__, "trimesh": trimesh.__version__,
    }


def print_tables(rows: list[dict], baseline: dict) -> None:
    stage_keys = ["read", *PREPARE_STEPS, "remesh", "write"]
    base_total, base_n = baseline["seconds"]["total"], baseline["source_vertices"]
    head = ["build", "verts", "grid"] + [STAGE_LABELS[k] for k in stage_keys] + ["total s", "× SFM-224", "× verts"]
    lines = [head]
    for r in rows:
        s = r["seconds"]
        lines.append([r["build"], str(r["source_vertices"]), f"{r['size']}"] + [f"{s[k]:.3f}" for k in stage_keys]
                     + [f"{s['total']:.3f}", f"{s['total'] / base_total:.2f}", f"{r['source_vertices'] / base_n:.1f}"])
    widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
    print("\nTimings (seconds, median over repeats)")
    for i, line in enumerate(lines):
        print("  ".join(cell.rjust(w) if j else cell.ljust(w) for j, (cell, w) in enumerate(zip(line, widths))))
        if i == 0:
            print("  ".join("-" * w for w in widths))

    print("\nPath and quality of each build (mirror error of the remeshed mean in mm; cell area / mean cell area)")
    print("(mirror map: topological = an involution mapping faces to faces, else geometric nearest reflection;"
          " embedding: flatten.MODES key)")
    qhead = ["build", "grid", "mirror map", "embedding", "weights", "flipped", "mirror p50", "mirror p95", "area min", "area p5", "area p95"]
    qlines = [qhead]
    for r in rows:
        m, a = r["quality"]["mirror_error_mm"], r["quality"]["cell_area_ratio"]
        path = "topological" if r["symmetric_topology"] else "geometric"
        qlines.append([r["build"], str(r["size"]), path, r["embedding_mode"], r["weights"], str(r["flipped_triangles"]),
                       f"{m['p50']:.3f}", f"{m['p95']:.3f}", f"{a['min']:.3f}", f"{a['p5']:.3f}", f"{a['p95']:.3f}"])
    widths = [max(len(line[i]) for line in qlines) for i in range(len(qhead))]
    for i, line in enumerate(qlines):
        print("  ".join(cell.ljust(w) for cell, w in zip(line, widths)).rstrip())
        if i == 0:
            print("  ".join("-" * w for w in widths))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one repeat instead of three")
    parser.add_argument("--repeats", type=int, default=None, help="repeats per build (default 3, 1 with --quick)")
    parser.add_argument("--out", type=Path, default=None, help="also write the results as JSON here")
    args = parser.parse_args(argv)
    repeats = args.repeats or (1 if args.quick else 3)
    bench_start = time.perf_counter()

    with tempfile.TemporaryDirectory(prefix="bench_assets_") as tmp:
        tmp = Path(tmp)
        sfm = pipeline.read_source("sfm")
        start = time.perf_counter()
        builds = [("sfm-nohint", 0), ("sfm-sub1", 1), ("sfm-sub2", 2)]
        files = {name: write_generic(tmp, name, sfm, levels) for name, levels in builds}
        setup = time.perf_counter() - start

        start = time.perf_counter()
        run_build("sfm", (224,), {}, tmp)  # warm-up: first calls into eos, pymeshlab, igl, h5py
        warm_up = time.perf_counter() - start

        rows = measure("sfm", "sfm", (112, 224, 448), {}, repeats, tmp)
        for name, _levels in builds:
            rows += measure(name, "generic", (224,), files[name], repeats, tmp)
        # the same builds with the other embedding modes of flatten.MODES (prepare's mirror_mode)
        rows += measure("sfm/topological", "sfm", (224,), {}, repeats, tmp, "topological")
        rows += measure("sfm-sub2/both-halves", "generic", (224,), files["sfm-sub2"], repeats, tmp, "both-halves")

    baseline = next(r for r in rows if (r["build"], r["size"]) == BASELINE)
    for r in rows:
        r["ratio_to_sfm_224"] = r["seconds"]["total"] / baseline["seconds"]["total"]
    info = machine()
    print(f"asset pipeline bench: {repeats} repeat(s), {info['cpu_count']} CPUs, {info['platform']}, Python {info['python']}")
    print(f"imports {IMPORT_SECONDS:.2f} s, subdivided inputs written in {setup:.2f} s, warm-up SFM-224 build {warm_up:.2f} s (not counted)")
    print_tables(rows, baseline)

    print("\nAcceptance targets (whole pipeline in-process: read + prepare + remesh + write)")
    results = []
    for (name, size), limit in TARGETS.items():
        row = next(r for r in rows if (r["build"], r["size"]) == (name, size))
        ok = row["seconds"]["total"] <= limit
        results.append({"build": name, "size": size, "limit_s": limit, "seconds": row["seconds"]["total"], "pass": ok})
        print(f"  {name} ({row['source_vertices']} vertices) at {size}: {row['seconds']['total']:.2f} s <= {limit:.0f} s  "
              f"{'PASS' if ok else 'FAIL'}")
    elapsed = time.perf_counter() - bench_start
    print(f"\nbench wall time {elapsed:.1f} s")

    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        report = {
            "date": datetime.date.today().isoformat(), "command": " ".join([Path(sys.executable).name, *sys.argv]),
            "repeats": repeats, "machine": info, "import_seconds": IMPORT_SECONDS, "warm_up_seconds": warm_up,
            "bench_seconds": elapsed, "baseline": {"build": BASELINE[0], "size": BASELINE[1]},
            "stage_names": STAGE_LABELS, "builds": rows, "targets": results,
        }
        args.out.write_text(json.dumps(report, indent=2, sort_keys=True))
        print(f"wrote {args.out}")
    return 0 if all(r["pass"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
