"""Small helpers shared by the sub-commands: axis options and output paths checked before
any work is done."""

from __future__ import annotations

import argparse
import os
import stat
from pathlib import Path

from echogui.core.errors import InputError
from echogui.core.geometry import AXES

AXIS_FLAGS = ("--head-axis", "--anterior-axis")


def axis_argument(parser: argparse.ArgumentParser, flag: str, default: str, help: str) -> None:
    parser.add_argument(flag, default=default, choices=list(AXES), help=help)


def join_axis_values(argv: list[str]) -> list[str]:
    """`--anterior-axis -z` as `--anterior-axis=-z`: argparse takes a value that starts with
    '-' for an option of its own and refuses it, though '-z' is a valid axis."""
    out, i = [], 0
    while i < len(argv):
        tok = argv[i]
        if tok in AXIS_FLAGS and i + 1 < len(argv) and argv[i + 1] in AXES:
            out.append(f"{tok}={argv[i + 1]}")
            i += 2
            continue
        out.append(tok)
        i += 1
    return out


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return a.resolve() == b.resolve()


def output_path(path: str, *inputs, inside_forbidden=()) -> Path:
    """Check that an output can be written before doing the work: its folder exists and is
    writable; it is not a folder, a FIFO, socket or device (os.replace would swap the special
    file for ours); it is none of `inputs` (an output onto its own input destroys it); it is
    not inside any folder of `inside_forbidden` (a session being exported)."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.exists():
        raise InputError("output folder does not exist", parent)
    if not parent.is_dir():
        raise InputError("output folder is not a folder", parent)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError("output folder is not writable", parent)
    try:
        st = p.stat()
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise InputError(f"cannot use the output path ({exc.strerror or exc})", p) from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise InputError("output path is a folder", p)
        if not stat.S_ISREG(st.st_mode):
            raise InputError("output path is a special file (FIFO, socket or device), not a file", p)
    for inp in inputs:
        if inp is not None and (p.exists() or p.is_symlink()) and _same_file(p, Path(inp)):
            raise InputError(f"output would overwrite the input {inp}", p)
        if inp is not None and p.resolve() == Path(inp).resolve():
            raise InputError(f"output would overwrite the input {inp}", p)
    for folder in inside_forbidden:
        f = Path(folder).resolve()
        if f == p.resolve().parent or f in p.resolve().parents:
            raise InputError(f"output must be outside the folder {folder}", p)
    return p


def output_folder(path: str, names, *inputs) -> Path:
    """A folder for the outputs `names`: an existing folder, or a new one in an existing,
    writable folder; each output checked as `output_path` (none of them onto an input)."""
    d = Path(path)
    if d.exists() and not d.is_dir():
        raise InputError("output folder path is a file", d)
    base = d if d.exists() else d.parent if str(d.parent) else Path(".")
    if not base.is_dir():
        raise InputError("output folder's parent does not exist", base)
    if not os.access(base, os.W_OK | os.X_OK):
        raise InputError("output folder is not writable", base)
    if d.exists():
        for name in names:
            output_path(str(d / name), *inputs)
    return d
