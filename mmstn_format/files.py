"""Input files from users: only regular files are opened.

Opening a FIFO for reading blocks until some other process writes to it (forever, in a batch
command given a folder with a FIFO named ``x.png``), and a device can stream without end, so
every reader of a user's file asks :func:`not_a_regular_file` first (issue 18). Torch-free,
shared by mmstn_assets and mmstn_runtime.
"""
from __future__ import annotations

import os
import stat
from typing import Optional

__all__ = ["not_a_regular_file"]

_KINDS = ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def not_a_regular_file(path) -> Optional[str]:
    """None when ``path`` is a regular file (a symlink to one counts), "no such file" when it
    is missing, else what it is instead ("not a regular file (a FIFO)"), never opening it."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return "no such file"
    except OSError as e:
        return f"cannot stat it ({e.strerror or type(e).__name__})"
    if stat.S_ISREG(mode):
        return None
    kind = next((name for test, name in _KINDS if test(mode)), "not a file")
    return f"not a regular file ({kind})"
