"""Files written atomically, and values made JSON-safe: the one writer every module uses.

:func:`write_atomically` writes through a temporary file in the target's folder, flushed and
synced, then renamed over the target with ``os.replace``: a reader sees the old file or the new
one, never a half-written one, and an interrupted write (an exception, Ctrl-C, SIGTERM handled as
an exception) removes its temporary file. The file gets the usual mode (``0666`` less the umask).

Temporary names carry their owner, ``.NAME.HOST-PID-RANDOM.tmp``: a process killed outright
(SIGKILL, a power cut) leaves its temporary file behind, and :func:`remove_stale_temporaries_of`
removes those of a target whose process on this host is gone.
"""
from __future__ import annotations

import json
import math
import os
import re
import secrets
import socket
import stat
from pathlib import Path
from typing import Any, BinaryIO, Callable

import numpy as np

__all__ = ["write_atomically", "write_text_atomically", "write_npz_atomically", "to_jsonable", "dumps_json",
           "read_regular_file", "read_npz_entry",
           "usual_mode", "owner_tag", "OWNER_TAG", "owner_is_gone", "remove_stale_temporaries_of", "host_name"]

#: The pattern of :func:`owner_tag`: ``HOST-PID-RANDOM``.
OWNER_TAG = r"(?P<host>[A-Za-z0-9_.]+)-(?P<pid>\d+)-[0-9a-f]{8}"


def host_name() -> str:
    """This host's name, reduced to the characters a file name and :data:`OWNER_TAG` allow."""
    return re.sub(r"[^A-Za-z0-9_.]", "_", socket.gethostname())[:40] or "host"


def owner_tag() -> str:
    """``HOST-PID-RANDOM``: which process on which host made a temporary file or folder."""
    return f"{host_name()}-{os.getpid()}-{secrets.token_hex(4)}"


def owner_is_gone(host: str, pid: int) -> bool:
    """True when the process ``pid`` of this host no longer runs (False for another host, this
    process, another user's live process or a PID that cannot be asked about)."""
    if host != host_name() or pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except (PermissionError, OverflowError, OSError, ValueError):
        return False
    return False


def remove_stale_temporaries_of(path: str | os.PathLike) -> list[Path]:
    """Remove the temporary files of :func:`write_atomically` for ``path`` that a killed process
    left (its owner on this host is gone). Returns what was removed."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    pattern = re.compile(rf"^\.{re.escape(path.name)}\.{OWNER_TAG}(\.[A-Za-z0-9]+)*\.tmp$")
    removed = []
    try:
        entries = list(folder.iterdir())
    except OSError:
        return removed
    for entry in entries:
        match = pattern.match(entry.name)
        if match and owner_is_gone(match["host"], int(match["pid"])):
            try:
                entry.unlink()
                removed.append(entry)
            except OSError:
                pass
    return removed


def usual_mode(base: int = 0o666) -> int:
    """``base`` less the process's umask: the mode ``open()`` would give a new file."""
    mask = os.umask(0)
    os.umask(mask)
    return base & ~mask


def write_atomically(path: str | os.PathLike, write: Callable[[BinaryIO], Any], *, suffix: str = ".tmp") -> Path:
    """Call ``write(binary_stream)`` on a temporary file beside ``path``, then rename it to ``path``."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    folder.mkdir(parents=True, exist_ok=True)
    temporary = folder / f".{path.name}.{owner_tag()}{suffix}"
    handle = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o600)
    try:
        with os.fdopen(handle, "wb") as stream:
            write(stream)
            stream.flush()
            os.fsync(stream.fileno())
        os.chmod(temporary, usual_mode())  # created 0600 while it is written
        os.replace(temporary, path)
    except BaseException:
        try:
            os.unlink(temporary)
        except FileNotFoundError:
            pass
        raise
    return path


def write_text_atomically(path: str | os.PathLike, text: str) -> Path:
    """``text`` (UTF-8) to ``path`` through :func:`write_atomically`."""
    return write_atomically(path, lambda stream: stream.write(text.encode("utf-8")))


def write_npz_atomically(arrays: dict, path: str | os.PathLike) -> Path:
    """``np.savez(path, **arrays)`` through :func:`write_atomically`."""
    return write_atomically(path, lambda stream: np.savez(stream, **arrays), suffix=".npz.tmp")


def to_jsonable(value: Any, finite: bool = True) -> Any:
    """``value`` with numpy arrays and scalars turned into lists and numbers, nested containers
    converted throughout, and NaN/inf into None (so that ``json.dumps(..., allow_nan=False)``
    writes valid JSON); with ``finite=False`` NaN and inf are kept (JSON's NaN and Infinity, as in
    the keys of the result store)."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v, finite) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v, finite) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist(), finite)
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) or not finite else None
    if isinstance(value, np.generic):
        return value.item()
    return value


def dumps_json(data: Any, **kwargs: Any) -> str:
    """Strict JSON text of ``data`` (see :func:`to_jsonable`)."""
    return json.dumps(to_jsonable(data), allow_nan=False, **kwargs)


def read_regular_file(path: str | os.PathLike, limit: int) -> bytes | None:
    """The bytes of ``path`` when it is a regular file (not a link, a folder, a pipe or a device)
    of at most ``limit`` bytes; None otherwise (a device is never opened, a pipe never waited on).
    Every reader of a file the program expects to be its own goes through this."""
    try:
        if not stat.S_ISREG(os.lstat(path).st_mode):
            return None
        handle = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    except OSError:
        return None
    try:
        info = os.fstat(handle)
        if not stat.S_ISREG(info.st_mode) or info.st_size > limit:
            return None
        with os.fdopen(handle, "rb", closefd=False) as stream:
            return stream.read(limit + 1)
    except OSError:
        return None
    finally:
        os.close(handle)


def read_npz_entry(path: str | os.PathLike, limit: int = 2 ** 33) -> dict[str, np.ndarray] | None:
    """The arrays of the ``.npz`` archive ``path`` as a dict, read through
    :func:`read_regular_file`; None when it is not a regular file of at most ``limit`` bytes.
    A damaged archive raises what numpy raises."""
    import io

    data = read_regular_file(path, limit)
    if data is None:
        return None
    with np.load(io.BytesIO(data), allow_pickle=False) as archive:
        return {name: archive[name] for name in archive.files}
