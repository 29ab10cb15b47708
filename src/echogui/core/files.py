"""What every reader asks of a path before it opens it (a module of its own so that the
readers of each format, `core.io` and `core.ply`, share it without importing each other)."""

from __future__ import annotations

import stat
from pathlib import Path

from echogui.core.errors import InputError


def regular_file(path: str | Path, what: str) -> Path:
    """`path` as a Path if it names an existing regular file (a symlink to one counts),
    else InputError: missing, or a folder, FIFO, socket or device (reading a FIFO would
    block, a device never ends)."""
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise InputError(f"no such {what}", path) from None
    except OSError as exc:
        raise InputError(f"cannot open {what} ({exc.strerror or exc})", path) from None
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{what} is not a regular file", path)
    return path
