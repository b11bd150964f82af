"""The ``300w`` folder recipe: the project's mirror of the 300-W crops, verified file by file,
or the same crops prepared from the user's copy of the official 300-W release.

Standard library only at import (Pillow is imported when crops are prepared), like the rest
of ``data_recipes``.

Lookup (:func:`fetch_300w`): ``<mirror>/300w/`` (its ``SHA256SUMS`` must have the recipe's
``sums_sha256``, every file it lists must match), else ``<cache>/300w/`` (a folder prepared
by ``--from``, verified against the ``SHA256SUMS`` written with it), else an error with the
manual steps. ``from_dir`` prepares ``<cache>/300w/`` from an official copy first.

The official layout (``from_dir``): ``lfpw/trainset``, ``lfpw/testset``, ``helen/trainset``,
``helen/testset``, ``afw`` (and optionally ``ibug``), folder names in any case; full-size
photos, each face annotated by ``NAME.pts`` beside ``NAME.jpg`` or, several faces per photo,
``NAME_1.pts``, ``NAME_2.pts``, ... beside ``NAME.jpg``. They become ``trainset/lfpw``,
``testset/lfpw``, ``trainset/helen``, ``testset/helen``, ``trainset/afw`` (and
``challenging/ibug``), one ``NAME.jpg`` / ``NAME_<k>.jpg`` crop with its ``.pts`` per face.

The crop protocol (that of the mirror, ../shared/README.md): the bounding box of the 68 points,
its centre, a square of side twice its longer edge, clipped at the photo's border (so some
crops are not square) and rounded outwards to whole pixels (``floor(c - e)``, ``ceil(c + e)``
with ``c`` the centre in 0-based pixel-centre values and ``e`` the longer edge, the mirror's
rule); downsized with Lanczos so that the
longer side is at most 320 px; JPEG quality 92. The points go through the same map with the
annotators' 1-based convention kept: the top-left pixel's centre is (1, 1) in the photo and in
the crop, so ``x_crop = (x - 0.5 - left) * w_crop / w_box + 0.5``.
"""
from __future__ import annotations

import math
import os
import re
import shutil
import tempfile
from importlib import resources
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Tuple

from .recipe import RecipeError, default_cache, default_mirror, sha256_file

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

__all__ = ["NAME", "OFFICIAL_FOLDERS", "MAX_SIDE", "JPEG_QUALITY", "fetch_300w", "verify_folder",
           "read_sums", "prepare_from_official", "official_faces", "crop_box_1based",
           "read_pts_1based", "mirror_sums_sha256"]

NAME = "300w"
MAX_SIDE = 320
JPEG_QUALITY = 92
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")
_FACE_SUFFIX = re.compile(r"^(?P<image>.+)_(?P<face>[1-9][0-9]{0,2})$")

#: official folder (lower-case parts) -> folder of the crops
OFFICIAL_FOLDERS: Dict[Tuple[str, ...], str] = {
    ("lfpw", "trainset"): "trainset/lfpw",
    ("lfpw", "testset"): "testset/lfpw",
    ("helen", "trainset"): "trainset/helen",
    ("helen", "testset"): "testset/helen",
    ("afw",): "trainset/afw",
    ("ibug",): "challenging/ibug",
}


def mirror_sums_sha256() -> str:
    """The sha256 of the mirror's ``SHA256SUMS`` (``sums_sha256`` in ``300w.toml``)."""
    text = resources.files("data_recipes").joinpath(f"{NAME}.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)["sums_sha256"]


# ---------------------------------------------------------------------------------------------
# Verification


def read_sums(path: Path) -> Dict[str, str]:
    """``{relative path: sha256}`` of a ``sha256sum``-style file (``SHA  ./PATH`` lines)."""
    out: Dict[str, str] = {}
    for i, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        sha, sep, rel = line.partition("  ")
        rel = rel.strip()
        if rel.startswith("./"):
            rel = rel[2:]
        parts = Path(rel).parts
        if (not sep or len(sha) != 64 or not rel or Path(rel).is_absolute()
                or ".." in parts):
            raise RecipeError(f"{path}: line {i} is not 'SHA256  ./PATH' inside the folder")
        out[rel] = sha.lower()
    if not out:
        raise RecipeError(f"{path}: lists no files")
    return out


def verify_folder(root: Path, expected_sums_sha256: Optional[str] = None,
                  progress: bool = False) -> int:
    """Check every file ``root/SHA256SUMS`` lists (and the list itself against
    ``expected_sums_sha256`` when given); returns the number of files.

    Raises:
        RecipeError: a missing file or a checksum mismatch (one line, the first problem).
    """
    root = Path(root)
    sums_path = root / "SHA256SUMS"
    if not sums_path.is_file():
        raise RecipeError(f"{sums_path}: missing (not a 300-W folder of this project)")
    if expected_sums_sha256 is not None:
        got = sha256_file(sums_path)
        if got != expected_sums_sha256:
            raise RecipeError(f"{sums_path}: sha256 mismatch, expected {expected_sums_sha256}, "
                              f"got {got}")
    sums = read_sums(sums_path)
    for rel, sha in _progress(sorted(sums.items()), "verifying 300w", progress):
        p = root / rel
        if not p.is_file():
            raise RecipeError(f"{p}: missing (listed in {sums_path})")
        got = sha256_file(p)
        if got != sha:
            raise RecipeError(f"{p}: sha256 mismatch, expected {sha}, got {got}")
    return len(sums)


def _progress(items, desc: str, progress: bool):
    if not progress:
        return items
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        return items
    return tqdm(items, desc=desc, unit="file", leave=False, dynamic_ncols=True)


# ---------------------------------------------------------------------------------------------
# The official layout


def read_pts_1based(path: Path) -> List[Tuple[float, float]]:
    """The points of an iBUG ``.pts`` file as written (1-based pixel coordinates)."""
    lines = [ln.strip() for ln in Path(path).read_text(encoding="utf-8").splitlines()]
    lines = [ln for ln in lines if ln]
    try:
        start, end = lines.index("{"), lines.index("}")
    except ValueError:
        raise RecipeError(f"{path}: not an iBUG .pts file (no '{{' ... '}}')") from None
    pts = []
    for ln in lines[start + 1:end]:
        parts = ln.split()
        try:
            if len(parts) != 2:
                raise ValueError
            pts.append((float(parts[0]), float(parts[1])))
        except ValueError:
            raise RecipeError(f"{path}: point {len(pts) + 1} must be 'x y', got {ln!r}") from None
    if len(pts) != 68:
        raise RecipeError(f"{path}: has {len(pts)} points, iBUG needs 68")
    return pts


def official_faces(folder: Path) -> Iterator[Tuple[Path, Path, str]]:
    """``(image, pts, output stem)`` of every annotated face in one official folder, sorted:
    ``NAME.pts`` beside ``NAME.<ext>`` (stem ``NAME``), or ``NAME_<k>.pts`` beside
    ``NAME.<ext>`` when there is no image ``NAME_<k>.*`` (stem ``NAME_<k>``)."""
    names = sorted(os.listdir(folder))
    images = {}
    for f in names:
        stem, ext = os.path.splitext(f)
        if ext.lower() in IMAGE_EXTENSIONS and (folder / f).is_file():
            images.setdefault(stem, f)
    for f in names:
        stem, ext = os.path.splitext(f)
        if ext != ".pts":
            continue
        if stem in images:
            yield folder / images[stem], folder / f, stem
            continue
        m = _FACE_SUFFIX.match(stem)
        if m is not None and m.group("image") in images:
            yield folder / images[m.group("image")], folder / f, stem
            continue
        raise RecipeError(f"{folder / f}: no image beside it ({stem}.jpg or, for face k of a "
                          f"photo, NAME.jpg beside NAME_<k>.pts)")


def crop_box_1based(points, width: int, height: int) -> Tuple[int, int, int, int]:
    """``(left, top, right, bottom)`` whole-pixel box (corner coordinates, right/bottom
    exclusive) of the protocol for ``points`` in 1-based pixel coordinates."""
    xs = [p[0] - 1.0 for p in points]  # 0-based pixel centres
    ys = [p[1] - 1.0 for p in points]
    # the centre as a 0-based pixel-centre value, floored / ceiled as a corner value: the
    # mirror's rule (reproduces its crop of image_0010 exactly; half a pixel off-centre)
    cx = (min(xs) + max(xs)) / 2.0
    cy = (min(ys) + max(ys)) / 2.0
    half = max(max(xs) - min(xs), max(ys) - min(ys))  # side / 2 = the longer edge
    left = max(0, int(math.floor(cx - half)))
    top = max(0, int(math.floor(cy - half)))
    right = min(width, int(math.ceil(cx + half)))
    bottom = min(height, int(math.ceil(cy + half)))
    if right - left < 2 or bottom - top < 2:
        raise ValueError("the landmarks' box lies outside the photo")
    return left, top, right, bottom


def _crop_face(image_path: Path, pts_path: Path, out_jpg: Path, out_pts: Path,
               max_side: int) -> None:
    from PIL import Image

    pts = read_pts_1based(pts_path)
    try:
        with Image.open(image_path) as im:
            im = im.convert("RGB")
            im.load()
    except (OSError, SyntaxError, ValueError) as e:
        raise RecipeError(f"{image_path}: not a readable image ({type(e).__name__})") from None
    try:
        left, top, right, bottom = crop_box_1based(pts, *im.size)
    except ValueError as e:
        raise RecipeError(f"{pts_path}: {e} ({im.size[0]}x{im.size[1]})") from None
    w, h = right - left, bottom - top
    f = min(1.0, max_side / max(w, h))
    nw, nh = max(1, int(round(w * f))), max(1, int(round(h * f)))
    crop = im.crop((left, top, right, bottom))
    if (nw, nh) != (w, h):
        crop = crop.resize((nw, nh), Image.LANCZOS)
    kx, ky = nw / w, nh / h
    crop.save(out_jpg, format="JPEG", quality=JPEG_QUALITY)
    lines = [f"{(x - 0.5 - left) * kx + 0.5:.3f} {(y - 0.5 - top) * ky + 0.5:.3f}"
             for x, y in pts]
    out_pts.write_text("version: 1\nn_points:  68\n{\n" + "\n".join(lines) + "\n}\n",
                       encoding="utf-8")


def _official_folders(src: Path) -> Dict[str, Path]:
    """``{crop folder: official folder}`` found under ``src`` (names matched in any case)."""
    found: Dict[str, Path] = {}
    for parts, target in OFFICIAL_FOLDERS.items():
        d = src
        for part in parts:
            match = [c for c in (os.listdir(d) if d.is_dir() else [])
                     if c.lower() == part and (d / c).is_dir()]
            if not match:
                d = None
                break
            d = d / match[0]
        if d is not None:
            found[target] = d
    return found


def prepare_from_official(src, dest, *, max_side: int = MAX_SIDE,
                          progress: bool = True) -> int:
    """Write the crops of an official 300-W copy at ``src`` into ``dest`` with their
    ``SHA256SUMS`` and a ``README.txt``; returns the number of faces.

    ``dest`` is built in a temporary sibling folder and renamed into place: on any error
    nothing is left. An existing ``dest`` is an error (never overwritten).
    """
    src, dest = Path(src).expanduser(), Path(dest).expanduser()
    if not src.is_dir():
        raise RecipeError(f"{src}: not a folder")
    if dest.exists():
        raise RecipeError(f"{dest}: already exists; remove it or choose another destination")
    folders = _official_folders(src)
    if not folders:
        raise RecipeError(f"{src}: no 300-W folders (expected "
                          + ", ".join("/".join(p) for p in OFFICIAL_FOLDERS) + ")")
    faces = [(target, img, pts, stem) for target, d in sorted(folders.items())
             for img, pts, stem in official_faces(d)]
    if not faces:
        raise RecipeError(f"{src}: no annotated faces (.pts files) in "
                          + ", ".join(str(d) for d in folders.values()))
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".part", dir=dest.parent))
    try:
        sums = []
        for target, img, pts, stem in _progress(faces, "cropping 300-W faces", progress):
            out = tmp / target
            out.mkdir(parents=True, exist_ok=True)
            _crop_face(img, pts, out / f"{stem}.jpg", out / f"{stem}.pts", max_side)
            for name in (f"{stem}.jpg", f"{stem}.pts"):
                sums.append(f"{sha256_file(out / name)}  ./{target}/{name}")
        (tmp / "SHA256SUMS").write_text("\n".join(sorted(sums, key=lambda s: s[66:])) + "\n",
                                        encoding="utf-8")
        (tmp / "README.txt").write_text(
            f"300-W crops prepared by `python -m data_recipes fetch 300w --from {src}`:\n"
            f"{len(faces)} faces, centre of the landmark box, side twice its longer edge, "
            f"clipped, at most {max_side} px (Lanczos), JPEG quality {JPEG_QUALITY}, .pts "
            "1-based as the originals.\nTerms: 300-W, research use only, not commercial; "
            "the photographs' copyright stays with their owners.\n", encoding="utf-8")
        os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return len(faces)


# ---------------------------------------------------------------------------------------------
# Fetch


def fetch_300w(*, mirror=None, cache=None, from_dir=None, progress: bool = True) -> Path:
    """The verified 300-W folder (holding ``trainset/`` and ``testset/``); see the module
    docstring for the order. ``mirror``: a mirror root, ``False`` for none, ``None`` for the
    default; ``cache``: the cache root (default ``$MMSTN_CACHE`` or ``~/.cache/mmstn``).

    Raises:
        RecipeError: (one line) a checksum mismatch, a missing file, a bad official copy, or
        no copy anywhere (with the manual steps).
    """
    cache_dir = (default_cache() if cache is None else Path(cache).expanduser()) / NAME
    if from_dir is not None:
        prepare_from_official(from_dir, cache_dir, progress=progress)
        verify_folder(cache_dir, progress=progress)
        return cache_dir
    root = None if mirror is False else (default_mirror() if mirror is None
                                         else Path(mirror).expanduser())
    if root is not None and (root / NAME).exists():
        verify_folder(root / NAME, mirror_sums_sha256(), progress=progress)
        return root / NAME
    if cache_dir.exists():
        verify_folder(cache_dir, progress=progress)
        return cache_dir
    from .recipe import load_recipe

    manual = load_recipe(NAME).file("SHA256SUMS").manual
    where = f"mirror {root / NAME} or cache {cache_dir}" if root is not None else f"cache {cache_dir}"
    raise RecipeError(f"300w: not found in {where}; it is a manual download: {manual}")
