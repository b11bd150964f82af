"""Write an output file through a temporary sibling and rename it into place (no half files).

(The runtime may not import mmstn_assets, which has the same helper for model files.)
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path next to ``path``; on success rename it to ``path``, else delete it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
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


def save_pil(picture, path) -> None:
    """Save a PIL image to ``path`` atomically, in the format of its extension (PNG by default)."""
    from PIL import Image

    image_format = Image.registered_extensions().get(os.path.splitext(str(path))[1].lower(), "PNG")
    with atomic_path(path) as temporary:
        picture.save(temporary, format=image_format)


def save_figure(figure, path, **kwargs) -> None:
    """``figure.savefig`` to ``path`` atomically (PNG)."""
    with atomic_path(path) as temporary:
        figure.savefig(temporary, format="png", **kwargs)
