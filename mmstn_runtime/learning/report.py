"""A self-contained ``report.html`` of a training run: config, curves, CED, contact sheet and the
metrics tables, every image inline (base64), so the file opens offline and can be mailed.

``write_report(run_dir, extra_dirs)`` collects, from the run folder and any evaluation folders
given (``mmstn eval --out``, ``mmstn normalize --out``): ``config.json``, ``metrics.csv`` (the
last validation row), ``metrics.json`` files, and the PNGs (curves first, then CED, contact
sheets, the rest). Missing pieces are left out; nothing is required but the folder.
"""
from __future__ import annotations

import base64
import csv
import html
import json
import os
from typing import Iterable, List, Optional

from mmstn_format.atomic import write_text

__all__ = ["write_report"]

_ORDER = ("curves", "ced", "contact", "average")


def _png_tag(path: str, title: str) -> str:
    with open(path, "rb") as f:
        data = base64.b64encode(f.read()).decode("ascii")
    return (f'<figure><img src="data:image/png;base64,{data}" alt="{html.escape(title)}">'
            f'<figcaption>{html.escape(title)}</figcaption></figure>')


def _table(rows: List[tuple], head=("figure", "value")) -> str:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.6g}"
        if isinstance(v, (list, dict)):
            return html.escape(json.dumps(v)[:200])
        return html.escape(str(v))

    body = "".join(f"<tr>{''.join(f'<td>{fmt(c)}</td>' for c in r)}</tr>" for r in rows)
    return (f"<table><thead><tr>{''.join(f'<th>{html.escape(h)}</th>' for h in head)}</tr>"
            f"</thead><tbody>{body}</tbody></table>")


def _flat(d: dict, prefix: str = "") -> List[tuple]:
    out = []
    for k, v in d.items():
        if isinstance(v, dict):
            out += _flat(v, f"{prefix}{k}.")
        elif isinstance(v, list) and len(v) > 8:
            out.append((f"{prefix}{k}", f"[{len(v)} values]"))
        else:
            out.append((f"{prefix}{k}", v))
    return out


def _last_validation(metrics_csv: str) -> Optional[List[tuple]]:
    """``[(figure, value)]`` of the last row with validation figures (NME in %), or None.

    Raises:
        ValueError: a metrics.csv that is not text, not CSV, or holds a non-number (one line).
    """
    try:
        with open(metrics_csv, newline="", encoding="utf-8") as f:
            rows = [r for r in csv.DictReader(f) if r.get("val_landmark_px")]
        if not rows:
            return None
        # one unit: NME (a fraction in metrics.csv) in %, like the curves
        return [(f"{k} (%)", 100 * float(v)) if "nme" in k else (k, float(v))
                for k, v in rows[-1].items() if k is not None and v not in ("", None)]
    except (csv.Error, UnicodeDecodeError, ValueError, TypeError) as e:
        raise ValueError(f"{metrics_csv}: not a readable metrics.csv ({type(e).__name__}: "
                         f"{str(e).splitlines()[0][:120] if str(e) else ''})") from None


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: the largest PNG inlined (a run's pictures are a few MB)
MAX_PNG_BYTES = 64 << 20


def _is_own_png(path: str, folder: str) -> bool:
    """A regular file inside ``folder`` (after symlinks: ``leak.png -> /etc/hostname`` is not)
    that starts with the PNG signature and is at most :data:`MAX_PNG_BYTES`."""
    real, root = os.path.realpath(path), os.path.realpath(folder)
    if os.path.commonpath([real, root]) != root or not os.path.isfile(real):
        return False
    if os.path.getsize(real) > MAX_PNG_BYTES:
        return False
    with open(real, "rb") as f:
        return f.read(len(PNG_SIGNATURE)) == PNG_SIGNATURE


def _pngs(folder: str) -> List[str]:
    names = sorted(n for n in os.listdir(folder) if n.lower().endswith(".png")
                   and _is_own_png(os.path.join(folder, n), folder))

    def rank(n):
        low = n.lower()
        return next((i for i, key in enumerate(_ORDER) if key in low), len(_ORDER)), low

    return [os.path.join(folder, n) for n in sorted(names, key=rank)]


def write_report(run_dir, extra_dirs: Iterable = (), title: Optional[str] = None) -> str:
    """Write ``run_dir/report.html`` (atomically) and return its path. Only real PNGs inside
    each folder are inlined (a symlink out of it, or a non-PNG named .png, is left out).

    Raises:
        ValueError: a malformed metrics.csv or config.json (one line naming it; nothing written).
    """
    run_dir = os.fspath(run_dir)
    folders = [run_dir] + [os.fspath(d) for d in extra_dirs]
    title = title or f"mmstn run {os.path.basename(os.path.abspath(run_dir))}"
    parts = [f"<h1>{html.escape(title)}</h1>"]
    cfg_path = os.path.join(run_dir, "config.json")
    metrics_csv = os.path.join(run_dir, "metrics.csv")
    if os.path.isfile(metrics_csv):
        rows = _last_validation(metrics_csv)
        if rows:
            parts.append("<h2>Last validation</h2>" + _table(rows))
    for folder in folders:
        for name in sorted(os.listdir(folder)) if os.path.isdir(folder) else []:
            if name.endswith(".json") and name != "config.json" and "metrics" in name:
                try:
                    with open(os.path.join(folder, name)) as f:
                        data = json.load(f)
                except (OSError, ValueError):
                    continue
                parts.append(f"<h2>{html.escape(os.path.join(os.path.basename(folder), name))}</h2>"
                             + _table(_flat(data if isinstance(data, dict) else {"value": data})))
    for folder in folders:
        if os.path.isdir(folder):
            for p in _pngs(folder):
                rel = os.path.relpath(p, os.path.dirname(run_dir.rstrip(os.sep)) or ".")
                parts.append(_png_tag(p, rel))
    if os.path.isfile(cfg_path):
        try:
            with open(cfg_path, encoding="utf-8") as f:
                cfg = json.load(f)
        except (UnicodeDecodeError, ValueError) as e:
            raise ValueError(f"{cfg_path}: not a readable config.json ({type(e).__name__})") from None
        if not isinstance(cfg, dict):
            raise ValueError(f"{cfg_path}: not a readable config.json (not an object)")
        parts.append("<h2>Config</h2>" + _table(_flat(cfg), ("key", "value")))
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
             "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;"
             "padding:2px 8px;text-align:left;font-size:13px}img{max-width:100%}"
             "figure{margin:1.5em 0}figcaption{color:#666;font-size:12px}")
    doc = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}"
           f"</title><style>{style}</style></head><body>{''.join(parts)}</body></html>\n")
    out = os.path.join(run_dir, "report.html")
    write_text(out, doc)
    return out
