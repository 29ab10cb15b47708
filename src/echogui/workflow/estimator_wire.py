"""The warm estimator's wire format: frames of one JSON header and one .npz body, over a pipe.

A frame is `[u32 length][JSON][u32 length][npz]` (big-endian lengths). Arrays travel in the
npz (read with allow_pickle=False), everything else in the JSON; an estimate's result
dataclasses are named by an allow-list and rebuilt field by field, so nothing from the other
side is ever unpickled or imported by a name it sends."""

from __future__ import annotations

import dataclasses
import io
import json
import math
import struct
from typing import BinaryIO

import numpy as np

from echogui.core.estimate import EstimateResult
from echogui.core.preprocessing import PreprocessResult, Stage
from echogui.core.probe_pose import ProbePose
from echogui.core.registration.result import Attempt, RegistrationResult

# the only types a frame can rebuild
TYPES = {c.__name__: c for c in (EstimateResult, PreprocessResult, Stage, RegistrationResult, Attempt, ProbePose)}
_LEN = struct.Struct(">I")


class WireError(RuntimeError):
    """A frame that is not one (the other side died mid-write, or sent garbage)."""


def encode(obj) -> tuple[object, dict]:
    """(JSON-able tree, arrays) for `obj`: arrays by reference, result dataclasses tagged."""
    arrays: dict[str, np.ndarray] = {}

    def enc(o):
        if isinstance(o, np.ndarray):
            key = f"a{len(arrays)}"
            arrays[key] = o
            return {"__nd__": key}
        if isinstance(o, (np.floating, np.integer, np.bool_)):
            return o.item()
        if isinstance(o, float) and not math.isfinite(o):
            return {"__float__": repr(o)}
        if dataclasses.is_dataclass(o) and not isinstance(o, type):
            fields = {f.name: enc(getattr(o, f.name)) for f in dataclasses.fields(o)}
            name = type(o).__name__
            return {"__dc__": name, "fields": fields} if name in TYPES else fields
        if isinstance(o, dict):
            if all(isinstance(k, str) for k in o):
                return {k: enc(v) for k, v in o.items()}
            return {"__items__": [[enc(k), enc(v)] for k, v in o.items()]}
        if isinstance(o, tuple):
            return {"__tuple__": [enc(v) for v in o]}
        if isinstance(o, (list, set)):
            return [enc(v) for v in o]
        if o is None or isinstance(o, (bool, int, float, str)):
            return o
        return repr(o)  # anything else (an Open3D object in an info dict) is shown, not carried

    return enc(obj), arrays


def decode(tree, arrays: dict):
    def dec(o):
        if isinstance(o, list):
            return [dec(v) for v in o]
        if not isinstance(o, dict):
            return o
        if "__nd__" in o:
            return arrays[o["__nd__"]]
        if "__float__" in o:
            return float(o["__float__"])
        if "__tuple__" in o:
            return tuple(dec(v) for v in o["__tuple__"])
        if "__items__" in o:
            return {_hashable(dec(k)): dec(v) for k, v in o["__items__"]}
        if "__dc__" in o:
            cls = TYPES.get(o["__dc__"])
            if cls is None:
                raise WireError(f"unknown type {o['__dc__']!r} in a frame")
            return cls(**{k: dec(v) for k, v in o["fields"].items()})
        return {k: dec(v) for k, v in o.items()}

    return dec(tree)


def _hashable(k):
    return tuple(k) if isinstance(k, list) else k


def write_frame(stream: BinaryIO, header: dict, arrays: dict | None = None) -> None:
    head = json.dumps(header).encode()
    buf = io.BytesIO()
    if arrays:
        np.savez(buf, **arrays)
    body = buf.getvalue()
    stream.write(_LEN.pack(len(head)) + head + _LEN.pack(len(body)) + body)
    stream.flush()


def _read_exact(stream: BinaryIO, n: int) -> bytes:
    out = bytearray()
    while len(out) < n:
        chunk = stream.read(n - len(out))
        if not chunk:
            raise EOFError("the pipe closed")
        out += chunk
    return bytes(out)


def read_frame(stream: BinaryIO) -> tuple[dict, dict]:
    """(header, arrays); EOFError at a clean end of the pipe, WireError on garbage."""
    (n,) = _LEN.unpack(_read_exact(stream, 4))
    try:
        header = json.loads(_read_exact(stream, n))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WireError(f"a frame header is not JSON: {exc}") from None
    (m,) = _LEN.unpack(_read_exact(stream, 4))
    arrays = {}
    if m:
        try:
            with np.load(io.BytesIO(_read_exact(stream, m)), allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (ValueError, OSError) as exc:
            raise WireError(f"a frame body is not an npz: {exc}") from None
    if not isinstance(header, dict):
        raise WireError("a frame header is not an object")
    return header, arrays
