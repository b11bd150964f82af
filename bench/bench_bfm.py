"""BFM-scale build benchmark: a 53490-vertex BFM 2009 source (fixture files in the exact formats)
at 224×224, with our embedding and with the paper's (``--uv paper``), against a same-run SFM
baseline. Also prints the quality figures and |uv_ours − uv_paper|.

    .venv/bin/python bench/bench_bfm.py [--repeats 3] [--size 224]

No BFM is distributed with the project: the source is ``tests/bfm_fixtures.py``'s mesh (the
real ``BFM_UV.mat`` triangulated and lifted to a face-like surface, 106466 triangles) with 8
identity components and 3DDFA-format expressions on the real 53215-vertex map.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mmstn_assets import geometry_image, matlab, pipeline  # noqa: E402
from tests import bfm_fixtures as bf  # noqa: E402
from tests.conftest import SFM_DIR  # noqa: E402


class _Folders:
    def __init__(self, root: Path):
        self.root = root

    def mktemp(self, name: str) -> Path:
        path = Path(tempfile.mkdtemp(prefix=name, dir=self.root))
        return path


def timed_build(source: str, size: int, out: Path, **options) -> tuple[float, dict, object, object]:
    start = time.perf_counter()
    prepared = pipeline.run_prepare(source, 5, 5, show_progress=False, **options)
    flatten = time.perf_counter() - start
    image = pipeline.to_geometry_image(prepared, size)
    geometry_image.write_model(out, image)
    return time.perf_counter() - start, {"prepare": flatten}, prepared, image


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--size", type=int, default=224)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as root:
        root = Path(root)
        start = time.perf_counter()
        files = bf.bfm_files(_Folders(root))
        print(f"fixture files written in {time.perf_counter() - start:.2f} s (53490 vertices, 106466 triangles)")
        cases = {
            "sfm (baseline)": ("sfm", {"folder": SFM_DIR}),
            "bfm2009 + 3ddfa, our embedding": ("bfm2009", {"bfm": files["bfm"], "expressions": files["tddfa"]}),
            "bfm2009 + 3ddfa, --uv paper": ("bfm2009", {"bfm": files["bfm"], "expressions": files["tddfa"], "uv": "paper"}),
        }
        results = {}
        for label, (source, options) in cases.items():
            times = []
            for _ in range(args.repeats):
                seconds, stages, prepared, image = timed_build(source, args.size, root / "model.h5", **options)
                times.append((seconds, stages["prepare"]))
            results[label] = (np.median([t[0] for t in times]), np.median([t[1] for t in times]), prepared, image)
        baseline = results["sfm (baseline)"][0]
        print(f"\nbuild at {args.size}x{args.size} (read + prepare + remesh + write), median of {args.repeats}:")
        for label, (seconds, prepare_s, _, _) in results.items():
            print(f"  {label:34s} {seconds:6.2f} s (prepare {prepare_s:5.2f} s)  x{seconds / baseline:5.1f} the SFM")
        print("\nquality:")
        for label, (_, _, prepared, image) in results.items():
            q = image.quality
            m, a = q["mirror_error_mm"], q["cell_area_ratio"]
            marks = ", ".join(f"{k} {v['mean']:.3f}" for k, v in q["landmark_error_mm"].items())
            print(f"  {label:34s} flips {q['flipped_triangles']}, coverage {100 * q['grid_coverage']:.1f} %, mirror mm p50 {m['p50']:.3f} "
                  f"p95 {m['p95']:.3f}, area p5 {a['p5']:.3f} p95 {a['p95']:.3f} min {a['min']:.3f}, landmarks mm {marks}")
        prepared = results["bfm2009 + 3ddfa, our embedding"][2]
        paper = matlab.read_paper_uv(bf.BFM_DIR / "BFM_UV.mat")
        difference = np.abs(prepared.uv[: len(paper)] - paper)
        distance = np.linalg.norm(prepared.uv[: len(paper)] - paper, axis=1)
        print(f"\n|uv_ours - uv_paper| per coordinate: mean {difference.mean():.4f}, max {difference.max():.4f}; "
              f"per vertex (euclidean): mean {distance.mean():.4f}, p95 {np.percentile(distance, 95):.4f}, max {distance.max():.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
