"""Write an output file through a temporary sibling and rename it into place (no half files).

Shared by mmstn_assets (model files, previews) and mmstn_runtime: it imports no torch.
"""

from __future__ import annotations

import contextlib
import glob
import os
import tempfile
from pathlib import Path


STALE_TMP_S = 3600.0  # a temporary without a pid in its name, untouched this long, is stale
DEAD_TMP_S = 60.0  # a dead writer's temporary must also be this old (a pid of another host
#                    sharing the folder looks dead here; its writer touches the file meanwhile)


def remove_stale_temporaries(path) -> list:
    """Delete the hidden ``.<name>.<pid>.<random>.tmp`` siblings of ``path`` whose writer
    process no longer exists and that are untouched for DEAD_TMP_S (a SIGKILLed build leaves
    one, up to tens of MB), and older ``.<name>.<random>.tmp`` ones untouched for
    STALE_TMP_S. Returns the removed paths."""
    import time

    path = Path(path)
    removed = []
    for tmp in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        middle = tmp.name[len(path.name) + 2:-len(".tmp")]
        pid = middle.split(".", 1)[0]
        try:
            age = time.time() - tmp.stat().st_mtime
            if "." in middle and pid.isdigit():
                if int(pid) == os.getpid() or _alive(int(pid)) or age < DEAD_TMP_S:
                    continue
            elif age < STALE_TMP_S:
                continue
            if tmp.is_file() and not tmp.is_symlink():
                tmp.unlink()
                removed.append(tmp)
        except OSError:
            pass
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path next to ``path``; on success rename it to ``path``, else delete it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp",
                                         dir=path.parent)
    os.close(handle)
    try:
        yield Path(temporary)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(temporary, 0o666 & ~umask)
        os.replace(temporary, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temporary)
        raise


def write_text(path, text: str) -> None:
    """Write ``text`` (utf-8) to ``path`` atomically."""
    with atomic_path(path) as temporary:
        temporary.write_text(text, encoding="utf-8")


def save_pil(picture, path, **params) -> None:
    """Save a PIL image to ``path`` atomically, in the format of its extension (PNG by default);
    ``params`` go to ``Image.save`` (e.g. ``quality`` for JPEG)."""
    from PIL import Image

    image_format = Image.registered_extensions().get(os.path.splitext(str(path))[1].lower(), "PNG")
    with atomic_path(path) as temporary:
        picture.save(temporary, format=image_format, **params)


def save_figure(figure, path, **kwargs) -> None:
    """``figure.savefig`` to ``path`` atomically (PNG)."""
    with atomic_path(path) as temporary:
        figure.savefig(temporary, format="png", **kwargs)
