"""Files written atomically, and values made JSON-safe: the one writer every module uses.

:func:`write_atomically` writes through a temporary file in the target's folder, flushed and
synced, then renamed over the target with ``os.replace``: a reader sees the old file or the new
one, never a half-written one, and an interrupted write (an exception, Ctrl-C, SIGTERM handled as
an exception) removes its temporary file. The file gets the usual mode (``0666`` less the umask).
"""
from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np

__all__ = ["write_atomically", "write_text_atomically", "write_npz_atomically", "to_jsonable", "dumps_json",
           "usual_mode"]


def usual_mode(base: int = 0o666) -> int:
    """``base`` less the process's umask: the mode ``open()`` would give a new file."""
    mask = os.umask(0)
    os.umask(mask)
    return base & ~mask


def write_atomically(path, write: Callable, *, suffix: str = ".tmp") -> Path:
    """Call ``write(binary_stream)`` on a temporary file beside ``path``, then rename it to ``path``."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    folder.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=folder)
    try:
        with os.fdopen(handle, "wb") as stream:
            write(stream)
            stream.flush()
            os.fsync(stream.fileno())
        os.chmod(temporary, usual_mode())  # mkstemp makes 0600
        os.replace(temporary, path)
    except BaseException:
        try:
            os.unlink(temporary)
        except FileNotFoundError:
            pass
        raise
    return path


def write_text_atomically(path, text: str) -> Path:
    """``text`` (UTF-8) to ``path`` through :func:`write_atomically`."""
    return write_atomically(path, lambda stream: stream.write(text.encode("utf-8")))


def write_npz_atomically(arrays: dict, path) -> Path:
    """``np.savez(path, **arrays)`` through :func:`write_atomically`."""
    return write_atomically(path, lambda stream: np.savez(stream, **arrays), suffix=".npz.tmp")


def to_jsonable(value):
    """``value`` with numpy arrays and scalars turned into lists and numbers, and NaN/inf into None
    (so that ``json.dumps(..., allow_nan=False)`` writes valid JSON)."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    return value


def dumps_json(data, **kwargs) -> str:
    """Strict JSON text of ``data`` (see :func:`to_jsonable`)."""
    return json.dumps(to_jsonable(data), allow_nan=False, **kwargs)
