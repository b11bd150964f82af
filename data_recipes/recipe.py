"""Data recipes: which files a source needs, their sha256, where to get them, under which licence.

Pure standard library (plus ``tqdm``, imported only when a download shows progress), so that
``mmstn_assets`` can import it without pulling in torch or numpy.

Lookup order for every file of a recipe (first hit wins; a checksum mismatch is an error
wherever it happens, never a reason to try the next place):

1. the data mirror: ``mirror`` argument, else ``$MMSTN_DATA_MIRROR``, else ``<repo>/../shared/data``
   when that directory exists; files are looked up in ``<mirror>/<recipe.mirror_subdir>/``.
   ``MMSTN_DATA_MIRROR=""`` (or ``mirror=False``) switches the mirror off.
2. the local cache: ``cache`` argument, else ``$MMSTN_CACHE``, else ``~/.cache/mmstn``; files
   live in ``<cache>/<recipe.name>/``.
3. a download (files with a URL, or a member of a downloaded archive) into a temporary file in
   the cache directory, verified, then renamed into place with ``os.replace``. Files without a
   URL are "manual": the error names the steps to obtain them and where to put them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import http.client
import os
import shutil
import tarfile
import tempfile
import urllib.error
import urllib.request
import zipfile
import zlib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Iterable, Mapping

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]


PACKAGE_DIR = Path(__file__).resolve().parent
REPO_ROOT = PACKAGE_DIR.parent
DEFAULT_MIRROR = REPO_ROOT.parent / "shared" / "data"
DOWNLOAD_TIMEOUT_S = 60.0
_CHUNK = 1 << 20


class RecipeError(Exception):
    """A missing, unobtainable or corrupt data file; ``str(err)`` is always a single line."""

    def __init__(self, message: str):
        super().__init__(_one_line(message))


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


# ---------------------------------------------------------------------------------------------
# Recipe model


@dataclass(frozen=True)
class Archive:
    """A downloadable archive (tar or zip) that some files of a recipe are members of."""

    id: str
    url: str
    sha256: str
    filename: str  # name of the archive in the cache


@dataclass(frozen=True)
class RecipeFile:
    """One file of a recipe.

    Exactly one way to obtain it: ``url`` (with ``sha256``), ``archive`` + ``member`` (with
    ``sha256``), or ``manual`` instructions. ``sha256 == ""`` means the checksum is unknown
    (licensed files we have never seen): presence is then all that fetch checks, and the
    reader of the format does a structural check (see ``check``).
    """

    name: str
    sha256: str = ""
    url: str | None = None
    manual: str | None = None
    licence: str = ""
    description: str = ""
    check: str = ""  # structural check the reader does (what the file must contain)
    kind: str = "file"  # "file" or "directory" (directories are always manual, never hashed)
    optional: bool = False  # missing manual optional files are skipped instead of an error
    path: str | None = None  # path relative to the recipe's base_url (url derived from it)
    archive: str | None = None  # id of an Archive this file is a member of
    member: str | None = None  # member path inside that archive

    @property
    def is_manual(self) -> bool:
        return self.url is None and self.archive is None


@dataclass(frozen=True)
class Recipe:
    name: str
    licence: str
    files: tuple[RecipeFile, ...]
    mirror_subdir: str
    title: str = ""
    provides: str = ""
    licence_url: str | None = None
    homepage: str | None = None
    base_url: str | None = None
    archives: Mapping[str, Archive] = field(default_factory=dict)

    def file(self, name: str) -> RecipeFile:
        for f in self.files:
            if f.name == name:
                return f
        raise RecipeError(f"recipe {self.name!r} has no file {name!r}; it has: "
                          + ", ".join(f.name for f in self.files))

    @property
    def filenames(self) -> list[str]:
        return [f.name for f in self.files]

    def with_base_url(self, base_url: str) -> "Recipe":
        """The same recipe with every base-URL-relative file (and archive) served from ``base_url``.

        Used by tests (a local HTTP server) and for private HTTP mirrors of the public files.
        """
        base = base_url if base_url.endswith("/") else base_url + "/"
        files = tuple(dataclasses.replace(f, url=base + f.path) if f.path is not None else f
                      for f in self.files)
        archives = {k: dataclasses.replace(a, url=base + a.filename)
                    for k, a in self.archives.items()}
        return dataclasses.replace(self, base_url=base, files=files, archives=archives)


def _recipe_text(name: str) -> str:
    res = resources.files("data_recipes").joinpath(f"{name}.toml")
    if not res.is_file():
        raise RecipeError(f"no recipe named {name!r}; known recipes: {', '.join(list_recipes())}")
    return res.read_text(encoding="utf-8")


def list_recipes() -> list[str]:
    """Names of the recipes shipped in the package, sorted."""
    root = resources.files("data_recipes")
    return sorted(p.name[: -len(".toml")] for p in root.iterdir()
                  if p.name.endswith(".toml") and p.is_file())


def load_recipe(name: str) -> Recipe:
    """Load ``data_recipes/<name>.toml`` and validate it."""
    text = _recipe_text(name)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise RecipeError(f"{name}.toml: invalid TOML: {err}") from None
    return recipe_from_dict(data, source=f"{name}.toml")


def _plain_name(value, where: str) -> str:
    """``value`` as one path component: no separator, not '.', '..' or empty (a name with a
    path in it would write outside the cache)."""
    text = str(value)
    if not text or "/" in text or "\\" in text or text in (".", "..") or "\0" in text:
        raise RecipeError(f"{where}: {text!r} must be a plain name, without a path")
    return text


def recipe_from_dict(data: Mapping, *, source: str = "<dict>") -> Recipe:
    """Build and validate a Recipe from the TOML schema (see docs/data.md)."""

    def need(mapping: Mapping, key: str, where: str):
        if key not in mapping or mapping[key] in ("", None):
            raise RecipeError(f"{source}: {where} has no {key!r}")
        return mapping[key]

    name = _plain_name(need(data, "name", "the recipe"), f"{source}: the recipe name")
    licence = _one_line(need(data, "licence", "the recipe"))
    base_url = data.get("base_url")
    if base_url and not base_url.endswith("/"):
        base_url += "/"
    recipe_manual = data.get("manual")

    archives = {}
    for aid, a in (data.get("archives") or {}).items():
        url = need(a, "url", f"archive {aid!r}")
        sha = need(a, "sha256", f"archive {aid!r}").lower()
        _check_sha(sha, f"{source}: archive {aid!r}")
        filename = _plain_name(a.get("filename") or url.rsplit("/", 1)[-1],
                               f"{source}: archive {aid!r} filename")
        archives[aid] = Archive(id=aid, url=url, sha256=sha, filename=filename)

    files = []
    seen = set()
    for i, f in enumerate(data.get("files") or []):
        fname = need(f, "name", f"file #{i + 1}")
        where = f"file {fname!r}"
        if fname in seen:
            raise RecipeError(f"{source}: {where} is listed twice")
        if "/" in fname or "\\" in fname or fname in (".", ".."):
            raise RecipeError(f"{source}: {where}: a file name must not contain a path")
        seen.add(fname)
        sha = str(f.get("sha256", "")).lower()
        if sha:
            _check_sha(sha, f"{source}: {where}")
        kind = f.get("kind", "file")
        if kind not in ("file", "directory"):
            raise RecipeError(f"{source}: {where}: kind must be 'file' or 'directory', "
                              f"not {kind!r}")
        url = f.get("url")
        path = f.get("path")
        archive = f.get("archive")
        member = f.get("member")
        if url is not None:
            path = None  # an explicit URL is not moved by with_base_url()
        elif archive is None and (path is not None or (base_url and not f.get("manual"))):
            # relative to the recipe's base_url; the path defaults to the file name
            if not base_url:
                raise RecipeError(f"{source}: {where} has a 'path' but the recipe has no base_url")
            path = path or fname
            url = base_url + path
        else:
            path = None
        if archive is not None:
            if archive not in archives:
                raise RecipeError(f"{source}: {where}: unknown archive {archive!r}")
            if not member:
                raise RecipeError(f"{source}: {where}: an archive file needs a 'member'")
        manual = f.get("manual", None if (url or archive) else recipe_manual)
        manual = _one_line(manual) if manual else None
        if (url or archive) and not sha:
            raise RecipeError(f"{source}: {where}: a downloadable file needs a sha256")
        if not (url or archive or manual):
            raise RecipeError(f"{source}: {where}: needs a url/path, an archive member or "
                              "'manual' instructions")
        if kind == "directory" and (url or archive or sha):
            raise RecipeError(f"{source}: {where}: a directory can only be manual, without sha256")
        files.append(RecipeFile(
            name=fname, sha256=sha, url=url, manual=manual,
            licence=_one_line(f.get("licence") or licence),
            description=_one_line(f.get("description", "")),
            check=_one_line(f.get("check", "")), kind=kind,
            optional=bool(f.get("optional", False)), path=path,
            archive=archive, member=member))
    if not files:
        raise RecipeError(f"{source}: recipe {name!r} lists no files")
    return Recipe(
        name=name, licence=licence, files=tuple(files),
        mirror_subdir=_plain_name(data.get("mirror_subdir") or name, f"{source}: mirror_subdir"),
        title=_one_line(data.get("title", "")), provides=_one_line(data.get("provides", "")),
        licence_url=data.get("licence_url"), homepage=data.get("homepage"),
        base_url=base_url, archives=archives)


def _check_sha(sha: str, where: str) -> None:
    if len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
        raise RecipeError(f"{where}: sha256 must be 64 hex digits, got {sha!r}")


# ---------------------------------------------------------------------------------------------
# Hashing

_verified: dict[tuple, str] = {}  # (path, size, mtime_ns, inode) -> sha256, this process only


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(_CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


def _sha256_cached(path: Path) -> str:
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns, st.st_ino)
    sha = _verified.get(key)
    if sha is None:
        sha = _verified[key] = sha256_file(path)
    return sha


def _verify(f: RecipeFile, path: Path, origin: str) -> None:
    if f.kind == "directory":
        if not path.is_dir():
            raise RecipeError(f"{f.name}: expected a directory, found a file (from {origin})")
        return
    if not path.is_file():
        raise RecipeError(f"{f.name}: expected a file, found a directory (from {origin})")
    if not f.sha256:
        return  # unknown checksum: the reader checks the structure
    got = _sha256_cached(path)
    if got != f.sha256:
        raise RecipeError(f"{f.name}: sha256 mismatch, expected {f.sha256}, got {got} "
                          f"(from {origin})")


# ---------------------------------------------------------------------------------------------
# Locations


def default_mirror() -> Path | None:
    """``$MMSTN_DATA_MIRROR`` ("" = none), else ``<repo>/../shared/data`` when it exists."""
    env = os.environ.get("MMSTN_DATA_MIRROR")
    if env is not None:
        return Path(env).expanduser() if env.strip() else None
    return DEFAULT_MIRROR if DEFAULT_MIRROR.is_dir() else None


def default_cache() -> Path:
    """``$MMSTN_CACHE`` else ``~/.cache/mmstn``; a recipe's files go in ``<cache>/<recipe>/``."""
    env = os.environ.get("MMSTN_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "mmstn"


def _mirror_dir(recipe: Recipe, mirror) -> Path | None:
    if mirror is False:
        return None
    root = default_mirror() if mirror is None else Path(mirror).expanduser()
    return None if root is None else root / recipe.mirror_subdir


def _cache_dir(recipe: Recipe, cache) -> Path:
    root = default_cache() if cache is None else Path(cache).expanduser()
    return root / recipe.name


# ---------------------------------------------------------------------------------------------
# Download


def _download(url: str, dest: Path, sha256: str, label: str, progress: bool) -> None:
    """Download ``url`` to ``dest`` through a temp file in dest's directory; verify; rename.

    On any failure no file (neither ``dest`` nor the temp file) is left behind.
    """
    dest.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_parts(dest)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".part", dir=dest.parent)
    tmp = Path(tmp_name)
    try:
        h = hashlib.sha256()
        try:
            req = urllib.request.Request(url, headers={"User-Agent": "mmstn-data-recipes"})
            with urllib.request.urlopen(req, timeout=DOWNLOAD_TIMEOUT_S) as resp, \
                    os.fdopen(fd, "wb") as out:
                fd = -1
                total = resp.headers.get("Content-Length")
                bar = _progress_bar(label, int(total) if total and total.isdigit() else None,
                                    progress)
                try:
                    for chunk in iter(lambda: resp.read(_CHUNK), b""):
                        out.write(chunk)
                        h.update(chunk)
                        if bar is not None:
                            bar.update(len(chunk))
                finally:
                    if bar is not None:
                        bar.close()
                out.flush()
                os.fsync(out.fileno())
        except urllib.error.HTTPError as err:
            raise RecipeError(f"{label}: download failed: HTTP {err.code} {err.reason} "
                              f"(from {url})") from None
        except urllib.error.URLError as err:
            raise RecipeError(f"{label}: download failed: {err.reason} (from {url})") from None
        except (OSError, ValueError, http.client.HTTPException) as err:
            # timeouts, resets, truncated bodies, bad URLs, disk full
            raise RecipeError(f"{label}: download failed: {type(err).__name__}: {err} "
                              f"(from {url})") from None
        _install_verified(tmp, dest, h.hexdigest(), sha256, label, url)
    finally:
        if fd != -1:
            os.close(fd)
        tmp.unlink(missing_ok=True)


STALE_PART_S = 10 * DOWNLOAD_TIMEOUT_S  # a live download writes at least every 60 s


def remove_stale_parts(dest: Path, older_than_s: float = None) -> list[Path]:
    """Delete the ``.<dest name>.*.part`` temporaries a killed download of ``dest`` left next
    to it, when untouched for ``older_than_s`` (default 10 minutes: a running download writes
    to its own at least every 60 s, so it is never taken). Returns what was removed."""
    import time

    limit = STALE_PART_S if older_than_s is None else older_than_s
    removed = []
    for part in dest.parent.glob(f".{dest.name}.*.part"):
        try:
            if part.is_file() and not part.is_symlink() and time.time() - part.stat().st_mtime > limit:
                part.unlink()
                removed.append(part)
        except OSError:
            pass
    return removed


def _install_verified(tmp: Path, dest: Path, got: str, expected: str, label: str, origin: str) -> None:
    """Rename the verified temp file into place; a checksum mismatch is a RecipeError."""
    if got != expected:
        raise RecipeError(f"{label}: sha256 mismatch, expected {expected}, got {got} (from {origin})")
    _make_readable(tmp)
    os.replace(tmp, dest)


def _progress_bar(label: str, total: int | None, progress: bool):
    if not progress:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        return None
    return tqdm(total=total, desc=label, unit="B", unit_scale=True, unit_divisor=1024,
                leave=False, dynamic_ncols=True)


def _make_readable(path: Path) -> None:
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def _extract_member(archive_path: Path, member: str, dest: Path, f: RecipeFile,
                    origin: str) -> None:
    """Extract one member of a tar/zip archive to ``dest`` (temp file, verify, os.replace)."""
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".part", dir=dest.parent)
    tmp = Path(tmp_name)
    try:
        h = hashlib.sha256()
        with os.fdopen(fd, "wb") as out:
            fd = -1
            try:
                with _open_member(archive_path, member) as src:
                    for chunk in iter(lambda: src.read(_CHUNK), b""):
                        out.write(chunk)
                        h.update(chunk)
            except (KeyError, EOFError, tarfile.TarError, zipfile.BadZipFile, OSError,
                    zlib.error) as err:
                raise RecipeError(f"{f.name}: cannot extract {member!r}: "
                                  f"{type(err).__name__}: {err} (from {origin})") from None
        _install_verified(tmp, dest, h.hexdigest(), f.sha256, f.name, f"{origin}!{member}")
    finally:
        if fd != -1:
            os.close(fd)
        tmp.unlink(missing_ok=True)


def _open_member(archive_path: Path, member: str):
    if zipfile.is_zipfile(archive_path):
        zf = zipfile.ZipFile(archive_path)
        return _Closing(zf.open(member), zf)
    tf = tarfile.open(archive_path)
    info = tf.getmember(member)
    if not info.isfile():
        tf.close()
        raise KeyError(f"{member} is not a regular file")
    return _Closing(tf.extractfile(info), tf)


class _Closing:
    """A member stream that also closes its archive."""

    def __init__(self, stream, owner):
        self._stream, self._owner = stream, owner

    def read(self, n=-1):
        return self._stream.read(n)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._stream.close()
        self._owner.close()


# ---------------------------------------------------------------------------------------------
# Fetch


def _manual_error(f: RecipeFile, recipe: Recipe, mirror_dir: Path | None, cache_dir: Path) -> str:
    where = f"cache {cache_dir}" if mirror_dir is None else \
        f"mirror {mirror_dir} or cache {cache_dir}"
    what = "directory" if f.kind == "directory" else "file"
    return (f"{f.name}: not found in {where}; it is a manual download: "
            f"{f.manual} Then put the {what} at {cache_dir / f.name} "
            f"(or in $MMSTN_DATA_MIRROR/{recipe.mirror_subdir}/).")


def resolve(recipe: Recipe, f: RecipeFile, *, mirror=None, cache=None,
            progress: bool = True) -> tuple[Path, str]:
    """Find or obtain one file: (path, origin), origin one of 'mirror', 'cache', 'download'."""
    mirror_dir = _mirror_dir(recipe, mirror)
    cache_dir = _cache_dir(recipe, cache)
    if mirror_dir is not None:
        p = mirror_dir / f.name
        if p.exists():
            _verify(f, p, str(p))
            return p, "mirror"
    p = cache_dir / f.name
    if p.exists():
        _verify(f, p, str(p))
        return p, "cache"
    if f.url is not None:
        _download(f.url, p, f.sha256, f.name, progress)
        return p, "download"
    if f.archive is not None:
        arch = recipe.archives[f.archive]
        apath = cache_dir / "_archives" / arch.filename
        if apath.exists():
            got = _sha256_cached(apath)
            if got != arch.sha256:
                raise RecipeError(f"{arch.filename}: sha256 mismatch, expected {arch.sha256}, "
                                  f"got {got} (from {apath})")
        else:
            _download(arch.url, apath, arch.sha256, f"{arch.filename} (for {f.name})", progress)
        _extract_member(apath, f.member, p, f, str(apath))
        return p, "download"
    raise RecipeError(_manual_error(f, recipe, mirror_dir, cache_dir))


def _install(src: Path, dst: Path, f: RecipeFile) -> None:
    """Put a verified file at ``dst`` as an independent copy (temp + os.replace): never a hard
    link, so editing the destination in place cannot change the cache or the mirror. A
    destination that already holds the verified content is left as it is."""
    if dst.exists() or dst.is_symlink():
        try:
            if dst.resolve() == src.resolve():
                return
            if (f.kind != "directory" and dst.is_file() and not dst.is_symlink()
                    and not os.path.samefile(src, dst) and f.sha256
                    and _sha256_cached(dst) == f.sha256):
                return
        except OSError:
            pass
    dst.parent.mkdir(parents=True, exist_ok=True)
    if f.kind == "directory":
        if dst.is_symlink() or dst.is_file():
            dst.unlink()
        elif dst.is_dir():
            raise RecipeError(f"{f.name}: {dst} already exists as a different directory; "
                              "remove it or choose another destination")
        os.symlink(src.resolve(), dst, target_is_directory=True)
        return
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dst.name}.", suffix=".part", dir=dst.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        shutil.copyfile(src, tmp)
        _make_readable(tmp)
        os.replace(tmp, dst)
    except OSError as err:
        raise RecipeError(f"{f.name}: cannot write {dst}: {err}") from None
    finally:
        tmp.unlink(missing_ok=True)


def fetch(name: str | Recipe, dest: str | os.PathLike | None = None, *, mirror=None,
          cache=None, progress: bool = True,
          files: Iterable[str] | None = None) -> dict[str, Path]:
    """Obtain every file of a recipe, verified; returns ``{filename: path}``.

    ``name``: a recipe name (see ``list_recipes()``) or a ``Recipe``.
    ``dest``: if given, the verified files are copied into this directory (never hard-linked:
    an edit there cannot reach the cache or mirror) and the returned paths point there
    (manual directories are symlinked).
    ``mirror``: a mirror root (its ``<mirror_subdir>`` is searched), ``False`` for none, ``None``
    for the default (``$MMSTN_DATA_MIRROR``, else ``<repo>/../shared/data`` if present).
    ``cache``: cache root (default ``$MMSTN_CACHE`` or ``~/.cache/mmstn``).
    ``files``: only these file names of the recipe (optional files then become required).
    Raises ``RecipeError`` (one line) on a checksum mismatch, failed download or missing
    manual file.
    """
    recipe = name if isinstance(name, Recipe) else load_recipe(name)
    wanted = None if files is None else list(files)
    selected = recipe.files if wanted is None else tuple(recipe.file(n) for n in wanted)
    out: dict[str, Path] = {}
    for f in selected:
        try:
            path, _origin = resolve(recipe, f, mirror=mirror, cache=cache, progress=progress)
        except RecipeError:
            if f.optional and f.is_manual and wanted is None and not _exists_anywhere(
                    recipe, f, mirror, cache):
                continue
            raise
        out[f.name] = path
    if dest is not None:
        dest = Path(dest).expanduser()
        for fname, path in list(out.items()):
            target = dest / fname
            _install(path, target, recipe.file(fname))
            out[fname] = target
    return out


def _exists_anywhere(recipe: Recipe, f: RecipeFile, mirror, cache) -> bool:
    m = _mirror_dir(recipe, mirror)
    in_mirror = m is not None and (m / f.name).exists()
    return in_mirror or (_cache_dir(recipe, cache) / f.name).exists()
