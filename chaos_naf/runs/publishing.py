"""Publishing a run folder safely: the checks of the output folder, the lock, the temporary sibling
the run is made in, the renames that put it in place, and what is kept when a run ends early.
:mod:`chaos_naf.runs.run_folder` says what a run folder holds and writes it through
:class:`RunWriter`.

What a run folder promises:

* :func:`check_out_dir` refuses, before any training, an output folder that cannot hold a run:
  an empty name, the working folder or one of its parents, the package or one of its parents or a
  folder inside it, the home folder, a symbolic link, an existing non-folder (a file, a device, a
  pipe), a mount point (another filesystem: it cannot be renamed), a non-empty folder without
  ``--overwrite`` and, with it, a folder that is not a run or holds anything, at any depth, that
  its ``summary.json`` does not list as the run's (:func:`foreign_content`), and a place where a
  real probe (a folder created, written, renamed and removed beside the target) fails, whatever
  ``os.access`` says;
* a run creates beside DIR only these, never through a symbolic link: the lock ``.DIR.lock``
  (``O_CREAT | O_EXCL``; one run per DIR at a time: it names its holder, host and PID, and a stale
  one, whose process on this host is gone, is taken over), the temporary folder
  ``.DIR.tmp-HOST-PID-RANDOM`` (``mkdir``; the run being made, its progress log included),
  ``.DIR.old-HOST-PID-RANDOM`` (the replaced run while the new one is moved in), the probe
  ``.DIR.probe-HOST-PID-RANDOM`` (``mkdir``), and the visible ``DIR.unpublished-TIME-PID`` and
  ``DIR.progress-TIME-PID.csv`` below (their names made first by ``mkdir`` or ``O_EXCL``);
  temporary siblings of this host whose process is gone are removed by the next check of the same
  target (a replaced run whose successor never arrived is restored first);
* :func:`write_run` publishes with signals held back: the old folder is renamed aside only after
  the new one is complete (and only when it is empty or, with ``overwrite``, a run holding nothing
  else, checked again at that moment), and restored if the new one cannot be moved in; a finished
  run that cannot be moved in is kept, visible, as ``DIR.unpublished-TIME-PID`` and the error names
  it; a run that ends before it is written (an error, an interruption) keeps its progress log as
  ``DIR.progress-TIME-PID.csv`` (:attr:`RunWriter.kept`) and removes everything else it made;
* :func:`path_inside` resolves a path a summary names against its run folder and refuses an
  absolute one or one that leaves the folder (``..``, symbolic links), so ``evaluate`` reads only
  files inside the folder.
"""
from __future__ import annotations

import contextlib
import itertools
import json
import os
import re
import secrets
import shutil
import signal
import stat
import threading
import time
from pathlib import Path, PurePosixPath
from typing import Callable, Iterator

from ..base.files import OWNER_TAG, dumps_json, host_name, owner_is_gone, owner_tag, read_regular_file

__all__ = ["RunFolderError", "RunWriter", "check_out_dir", "check_path_text", "check_free_space", "foreign_content",
           "recorded_files", "remove_stale_temporaries", "SUMMARY_FORMAT", "MAX_SUMMARY_BYTES", "LOCK_FORMAT",
           "NAME_MAX", "tree", "keep_beside"]

#: The largest summary.json ``evaluate`` reads (a 100-learner summary is well under a megabyte).
MAX_SUMMARY_BYTES = 64 * 2 ** 20

_PACKAGE = Path(__file__).resolve().parent.parent

#: The ``format`` of a run's ``summary.json``, whose ``files`` list what the run wrote.
SUMMARY_FORMAT = "chaos_naf.training"

#: The ``format`` of a run's lock file ``.DIR.lock``.
LOCK_FORMAT = "chaos_naf.run_lock"

#: Open flags that refuse a symbolic link as the last part of a path (where the system has them).
_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)


class RunFolderError(ValueError):
    """A run folder that cannot be written or read: one line naming it and what is expected."""


_SIBLING = re.compile(rf"^\.(?P<name>.+)\.(?P<kind>tmp|old|probe)-{OWNER_TAG}$")

#: Temporary folders this process is writing now (never stale).
_ACTIVE: set[str] = set()


def _kind_of(path: Path) -> str:
    mode = os.lstat(path).st_mode
    for test, kind in ((stat.S_ISLNK, "a symbolic link"), (stat.S_ISREG, "a file"), (stat.S_ISCHR, "a device"),
                       (stat.S_ISBLK, "a device"), (stat.S_ISFIFO, "a named pipe"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return kind
    return "not a folder"


def remove_stale_temporaries(target: Path) -> list[Path]:
    """Remove the temporary siblings of ``target`` (``.NAME.tmp-*``, ``.NAME.old-*``, ``.NAME.probe-*``)
    that runs on this host left when they were killed (their process is gone). A replaced run
    whose successor never arrived (``.NAME.old-*`` while NAME is missing) is renamed back to NAME.
    Returns what was removed or restored."""
    target = Path(target)
    try:
        entries = sorted(target.parent.iterdir())
    except OSError:
        return []
    stale = []
    for entry in entries:
        match = _SIBLING.match(entry.name)
        if not match or match["name"] != target.name or str(entry) in _ACTIVE:
            continue
        pid = int(match["pid"])
        ours_and_idle = match["host"] == host_name() and pid == os.getpid()   # left by an earlier call
        if ours_and_idle or owner_is_gone(match["host"], pid):
            stale.append((match["kind"], entry))
    done = []
    for kind, entry in sorted(stale, key=lambda item: item[0] != "old"):   # restore before removing
        try:
            if kind == "old" and not os.path.lexists(target) and entry.is_dir() and not entry.is_symlink():
                os.rename(entry, target)
            elif entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
            done.append(entry)
        except OSError:
            pass  # not ours to force; the next run tries again
    return done


#: The longest name of one file or folder (POSIX's NAME_MAX of the usual filesystems).
NAME_MAX = 255


def check_path_text(text: str, flag: str) -> None:
    """Refuse (:class:`RunFolderError`, one line) a path the program could not name in its output
    or that no filesystem holds, before it is looked at: bytes that are not UTF-8, or a part
    longer than :data:`NAME_MAX` bytes."""
    try:
        encoded = [part.encode("utf-8") for part in text.split("/")]
    except UnicodeEncodeError:
        raise RunFolderError(f"{flag} {text!r} is not valid UTF-8; name it in UTF-8") from None
    if any(len(part) > NAME_MAX for part in encoded):
        raise RunFolderError(f"{flag} {text[:60]!r}...: a name in it is longer than the {NAME_MAX} bytes a "
                             f"filesystem allows") from None


def _target(out) -> Path:
    """``out`` as the absolute path a run is written to, refused (one line) when it cannot be one."""
    if not isinstance(out, (str, os.PathLike)):
        raise RunFolderError(f"--out must be a folder path; got {type(out).__name__}")
    text = os.fspath(out)
    if isinstance(text, bytes) or not text.strip():
        raise RunFolderError(f"--out must name a folder; got {text!r}")
    if "\0" in text:
        raise RunFolderError(f"--out {text!r} contains a NUL character")
    check_path_text(text, "--out")
    out = Path(text)
    if os.path.basename(text.rstrip("/" + os.sep)) in (".", "..") and text.strip() not in (".", "./"):
        raise RunFolderError(f"--out {text!r} ends in {os.path.basename(text.rstrip('/' + os.sep))!r}, so it names "
                             f"the folder above, not a folder of its own; name the run's folder")
    if out.is_symlink():
        raise RunFolderError(f"--out {text!r} is a symbolic link; name the folder it points to, or another one")
    real = out.resolve()
    cwd = Path.cwd().resolve()
    if real == cwd or real in cwd.parents:
        raise RunFolderError(f"--out {text!r} is the working folder or one of its parents ({str(real)!r}); "
                             f"name a new folder for the run")
    if real == _PACKAGE or real in _PACKAGE.parents or _PACKAGE in real.parents:
        raise RunFolderError(f"--out {text!r} is the chaos_naf package, one of its parents or a folder inside "
                             f"it ({str(real)!r}); name a folder elsewhere")
    try:
        home = Path.home().resolve()
    except (RuntimeError, KeyError, OSError):
        home = None
    if home is not None and (real == home or real in home.parents):
        raise RunFolderError(f"--out {text!r} is the home folder or one of its parents; name a new folder")
    if len(real.name.encode()) > 180:
        raise RunFolderError(f"--out {text!r}: the folder name is too long (at most 180 bytes, to leave room "
                             f"for its temporary siblings)")
    return real


def tree(folder: Path, below: str = "") -> Iterator[tuple[str, os.DirEntry]]:
    """``(relative path, os.DirEntry)`` of everything under ``folder``, by name, each folder just
    before what it holds (a consumer that stops there reads no further); links are not followed."""
    with os.scandir(folder / below if below else folder) as scan:
        entries = sorted(scan, key=lambda entry: entry.name)
    for entry in entries:
        relative = f"{below}/{entry.name}" if below else entry.name
        yield relative, entry
        if entry.is_dir(follow_symlinks=False):
            yield from tree(folder, relative)


def _is_clean_relative(name) -> bool:
    """True for a relative POSIX path of plain parts (no ``.``, ``..``, empty part or backslash)."""
    if not isinstance(name, str) or not name or "\\" in name or "\0" in name:
        return False
    path = PurePosixPath(name)
    return not path.is_absolute() and path.as_posix() == name and all(part not in (".", "..") for part in path.parts)


def recorded_files(folder: str | os.PathLike) -> set[str] | None:
    """The files a run folder records as its own: the ``files`` of its ``summary.json`` (which
    lists itself). None when ``folder`` holds no such summary (a regular file of at most
    :data:`MAX_SUMMARY_BYTES`, of :data:`SUMMARY_FORMAT`, listing clean relative paths)."""
    data = read_regular_file(Path(folder) / "summary.json", MAX_SUMMARY_BYTES)
    if data is None:
        return None
    try:
        summary = json.loads(data.decode("utf-8"))
    except (ValueError, RecursionError):
        return None
    files = summary.get("files") if isinstance(summary, dict) and summary.get("format") == SUMMARY_FORMAT else None
    if not isinstance(files, list) or not all(_is_clean_relative(name) for name in files):
        return None
    return set(files) if "summary.json" in files else None


def foreign_content(folder: str | os.PathLike) -> str | None:
    """None when ``folder`` is empty, or is a run folder holding nothing but files its summary
    records (:func:`recorded_files`: regular files, not links) and the folders they are in, at any
    depth; else what it holds besides, as words for an error line."""
    folder = Path(folder)
    if folder.is_symlink() or not folder.is_dir():
        return "is not a folder"
    entries = tree(folder)
    try:
        first = next(entries, None)
        if first is None:
            return None
        files = recorded_files(folder)
        if files is None:
            return (f"is not a run folder (it holds {first[0]!r} and no summary.json of chaos-naf train that "
                    f"lists a run's files)")
        folders = {str(parent) for name in files for parent in PurePosixPath(name).parents if str(parent) != "."}
        for relative, entry in itertools.chain([first], entries):
            ours = (relative in folders if entry.is_dir(follow_symlinks=False)
                    else relative in files and entry.is_file(follow_symlinks=False))
            if not ours:
                return f"holds {relative!r}, which no run wrote"
    except OSError as error:
        return f"cannot be read ({error.strerror or error})"
    except RecursionError:
        return "cannot be read (its folders are nested too deep)"
    return None


def check_out_dir(out: str | os.PathLike, overwrite: bool) -> Path:
    """Refuse (:class:`RunFolderError`, one line) an output folder that cannot take a run, before
    anything is trained: see the module's docstring. Removes stale temporary siblings of the same
    target and returns the absolute path the run will be written to."""
    real = _target(out)
    text = os.fspath(out)
    if os.path.lexists(real):
        if not real.is_dir():
            raise RunFolderError(f"--out {text!r} exists and is {_kind_of(real)}, not a folder")
        if os.path.ismount(real):
            raise RunFolderError(f"--out {text!r} is a mount point (another filesystem), which cannot be "
                                 f"replaced; name a folder inside it")
        try:
            non_empty = any(real.iterdir())
        except OSError as error:
            raise RunFolderError(f"--out {text!r} cannot be read ({error.strerror or error})") from None
        if non_empty and not overwrite:
            raise RunFolderError(f"--out {text!r} exists and is not empty; pass --overwrite to replace it")
        foreign = foreign_content(real)
        if foreign is not None:
            raise RunFolderError(f"--out {text!r} {foreign}; --overwrite replaces only a run folder holding "
                                 f"nothing but the run's files")
        parent_mode = os.stat(real.parent)
        if (parent_mode.st_mode & stat.S_ISVTX and hasattr(os, "geteuid") and os.geteuid() != 0
                and os.lstat(real).st_uid != os.geteuid() and parent_mode.st_uid != os.geteuid()):
            raise RunFolderError(f"--out {text!r} belongs to another user in a sticky folder; it cannot be "
                                 f"replaced")
    probe_base = real.parent
    while not os.path.lexists(probe_base):
        probe_base = probe_base.parent
    if not probe_base.is_dir():
        raise RunFolderError(f"--out {text!r}: cannot create it ({str(probe_base)!r} is {_kind_of(probe_base)}, "
                             f"not a folder)")
    _probe(probe_base, real.name, text)
    remove_stale_temporaries(real)
    return real


def _probe(folder: Path, name: str, text: str) -> None:
    """Create a folder in ``folder``, write and sync a file in it, rename the folder and remove
    both: what writing a run there takes. A failure is a one-line :class:`RunFolderError`."""
    probe = folder / f".{name}.probe-{owner_tag()}"
    moved = probe.with_name(probe.name[:-8] + secrets.token_hex(4))
    created = []
    try:
        os.mkdir(probe)
        created.append(probe)
        with open(probe / "probe", "xb") as stream:
            created.insert(0, probe / "probe")
            stream.write(b"chaos_naf write probe\n" * 64)
            stream.flush()
            os.fsync(stream.fileno())
        os.rename(probe, moved)
        created = [moved / "probe", moved]
    except OSError as error:
        reason = error.strerror or str(error)
        raise RunFolderError(f"--out {text!r}: cannot write a run in {str(folder)!r} ({reason})") from None
    finally:
        for path in created:
            with contextlib.suppress(OSError):
                path.rmdir() if path.name != "probe" else path.unlink()


@contextlib.contextmanager
def _signals_held():
    """Hold back SIGINT, SIGTERM and SIGHUP inside the block: one that arrives is recorded and
    raised again when the block ends, so that the renames of a publication are never cut between
    the first and the second (Python runs signal handlers in the main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    previous = {}
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):
        signum = getattr(signal, name, None)
        current = None if signum is None else signal.getsignal(signum)
        if current is None or current is signal.SIG_IGN:
            continue
        previous[signum] = current
        signal.signal(signum, lambda received, frame: pending.append(received))
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        if pending:
            signal.raise_signal(pending[0])


def keep_beside(source: Path, out: Path, kind: str, suffix: str = "") -> Path | None:
    """Move ``source`` (a file or a folder) to a new visible sibling of ``out``,
    ``OUT.KIND-TIME-PID`` + ``suffix``: the name is first made by this process alone (an empty folder
    or file, created exclusively; a random part is added when the name is taken), then ``source``
    is renamed onto it. Returns the new path, or None when ``source`` cannot be moved."""
    stamp = f"{out.name}.{kind}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    is_folder = source.is_dir() and not source.is_symlink()
    for extra in ("", *(f"-{secrets.token_hex(4)}" for _ in range(4))):
        keep = out.with_name(stamp + extra + suffix)
        try:
            if is_folder:
                os.mkdir(keep)
            else:
                os.close(os.open(keep, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW, 0o600))
        except FileExistsError:
            continue
        except OSError:
            return None
        try:
            os.rename(source, keep)
        except OSError:
            with contextlib.suppress(OSError):
                keep.rmdir() if is_folder else keep.unlink()
            return None
        return keep
    return None


def _unpublished(temporary: Path, out: Path) -> Path:
    """Rename a finished run that cannot take its place to a visible sibling (or leave it)."""
    return keep_beside(temporary, out, "unpublished") or temporary


def _publish(temporary: Path, out: Path, overwrite: bool = True) -> None:
    """Move the finished ``temporary`` folder to ``out``, which may be missing, an empty folder or,
    when ``overwrite``, a run folder holding nothing else (:func:`foreign_content`, checked here
    again). The old one is renamed aside only here, and restored if the new one cannot follow; a
    finished run that cannot be moved in is kept as a visible ``OUT.unpublished-TIME-PID``
    sibling, named in the error."""
    with _signals_held():
        if os.path.lexists(out):
            if not overwrite:
                problem = (None if out.is_dir() and not out.is_symlink() and not any(out.iterdir())
                           else "appeared while this run trained and is not empty")
            else:
                problem = foreign_content(out)
            if problem is not None:
                keep = _unpublished(temporary, out)
                raise RunFolderError(f"--out {str(out)!r} {problem}; the new run is kept in {str(keep)!r}")
        trash = None
        try:
            if os.path.lexists(out):
                trash = out.with_name(f".{out.name}.old-{owner_tag()}")
                os.rename(out, trash)
            os.rename(temporary, out)
        except OSError as error:
            if trash is not None and not os.path.lexists(out):
                with contextlib.suppress(OSError):
                    os.rename(trash, out)
            keep = _unpublished(temporary, out)
            raise RunFolderError(f"could not move the finished run into {str(out)!r} "
                                 f"({error.strerror or error}); it is kept in {str(keep)!r}") from None
        if trash is not None:
            shutil.rmtree(trash, ignore_errors=True)


# ------------------------------------------------------------------------------------- the lock
def _lock_path(out: Path) -> Path:
    return out.with_name(f".{out.name}.lock")


def _flock(handle: int, wait: bool) -> bool:
    """``fcntl.flock`` on ``handle`` for this process: False when another process holds it; True
    also where the system or the filesystem has no such locks (the holder's PID then decides)."""
    try:
        import fcntl
    except ImportError:
        return True
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
    except BlockingIOError:
        return False
    except OSError:
        return True
    return True


def _holder(handle: int) -> tuple[str, int] | None:
    """``(host, pid)`` that an open lock file names, or None when it names none (empty, cut short, or
    not a lock of chaos-naf)."""
    try:
        data = json.loads(os.pread(handle, 4096, 0).decode("utf-8"))
    except (OSError, ValueError, RecursionError):
        return None
    if not isinstance(data, dict) or data.get("format") != LOCK_FORMAT:
        return None
    host, pid = data.get("host"), data.get("pid")
    if not isinstance(host, str) or not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0:
        return None
    return host, pid


def _same_file(handle: int, path: Path) -> bool:
    """True while ``path`` is still the file ``handle`` has open (not removed or replaced)."""
    try:
        opened, named = os.fstat(handle), os.lstat(path)
    except OSError:
        return False
    return (opened.st_dev, opened.st_ino) == (named.st_dev, named.st_ino)


def _take_over(path: Path, mine: bytes, where: str):
    """Take over the existing lock ``path`` when its holder is gone: its process on this host no
    longer runs and (where the filesystem has ``flock``) nobody holds it. Returns the open handle,
    the lock rewritten to name this process; or the reason to wait and look again (the lock went or
    was replaced, or names nobody yet); raises :class:`RunFolderError` when a live run holds it or
    it is not a lock of chaos-naf."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return "went away"
    except OSError as error:
        raise RunFolderError(f"{where}: its lock {str(path)!r} cannot be read ({error.strerror or error})") from None
    if not stat.S_ISREG(mode):
        kind = "a folder" if stat.S_ISDIR(mode) else _kind_of(path)
        raise RunFolderError(f"{where}: {str(path)!r}, where its lock goes, is {kind}, not a lock of chaos-naf; "
                             f"remove it if no run is writing there")
    flags, writable = _NOFOLLOW | getattr(os, "O_NONBLOCK", 0), True
    try:
        try:
            handle = os.open(path, os.O_RDWR | flags)
        except PermissionError:     # another user's: it can still name its holder
            handle, writable = os.open(path, os.O_RDONLY | flags), False
    except FileNotFoundError:
        return "went away"
    except OSError as error:
        raise RunFolderError(f"{where}: its lock {str(path)!r} cannot be opened ({error.strerror or error})") from None
    try:
        free = _flock(handle, wait=False)
        if not _same_file(handle, path):
            return "was replaced"
        holder = _holder(handle)
        if holder is None:
            if os.fstat(handle).st_size == 0:
                return "names no holder (it is empty)"
            raise RunFolderError(f"{where}: {str(path)!r}, where its lock goes, is not a lock of chaos-naf; "
                                 f"remove it if no run is writing there")
        host, pid = holder
        if not (free and owner_is_gone(host, pid)):
            raise RunFolderError(f"{where} is being written by another run (process {pid} on host {host!r}, lock "
                                 f"{str(path)!r}); wait for it to end or name another folder")
        if not writable:
            raise RunFolderError(f"{where}: the lock {str(path)!r} of a run that is gone cannot be taken over (it "
                                 f"is not this user's); remove it")
        os.ftruncate(handle, 0)
        os.pwrite(handle, mine, 0)
        os.fsync(handle)
        taken, handle = handle, None
        return taken
    finally:
        if handle is not None:
            os.close(handle)


def _take_lock(out: Path) -> int:
    """Hold the lock of ``out``: the file ``.OUT.lock`` beside it, created exclusively (never
    through a link) and naming this process (:data:`LOCK_FORMAT`, host and PID), ``flock``-ed while
    it is held; a stale one is taken over (:func:`_take_over`). Returns its open handle
    (:func:`_release_lock`); a lock held by a live run is a one-line :class:`RunFolderError`."""
    path = _lock_path(out)
    where = f"--out {str(out)!r}"
    mine = (dumps_json({"format": LOCK_FORMAT, "host": host_name(), "pid": os.getpid()}) + "\n").encode()
    reason = "keeps changing"
    for _ in range(50):
        try:
            handle = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL | _NOFOLLOW, 0o666)
        except FileExistsError:
            outcome = _take_over(path, mine, where)
            if isinstance(outcome, int):
                return outcome
            reason = outcome
            time.sleep(0.02)
            continue
        except OSError as error:
            raise RunFolderError(f"{where}: cannot create its lock {str(path)!r} ({error.strerror or error})") from None
        try:
            os.write(handle, mine)
            _flock(handle, wait=True)   # another run may look at it a moment, and lets it go
        except BaseException:
            _release_lock(handle, path)
            raise
        return handle
    raise RunFolderError(f"{where}: its lock {str(path)!r} {reason}; remove it if no run is writing there")


def _release_lock(handle: int, path: Path) -> None:
    """Remove the lock ``path`` (when it is still the file this process holds) and let it go."""
    try:
        if _same_file(handle, path):
            os.unlink(path)
    except OSError:
        pass
    finally:
        os.close(handle)


# ------------------------------------------------------------------------------ writing a run
class RunWriter:
    """A run being made, as a context manager::

        with RunWriter(out, overwrite=False) as run:
            log = CsvProgressLog(run.folder / "progress.csv", seeds)    # optional
            result = train(...)
            summary = publish_result(run, result)     # chaos_naf.runs.run_folder

    Entering takes the lock of ``out`` (``.OUT.lock``, :func:`_take_lock`: one run per folder at a
    time) and creates the temporary folder ``run.folder`` (``.OUT.tmp-HOST-PID-RANDOM``, with any
    missing parents of ``out``), where the caller may write the progress log; :meth:`publish`
    has the run written into it and moves it into place (:func:`_publish`). Leaving removes the lock;
    when the block ends before the run is handed to :func:`_publish` (an exception, an
    interruption), it also removes the temporary folder and the parents it made, and keeps the
    progress log, if there is one, as ``OUT.progress-TIME-PID.csv`` (:attr:`kept`)."""

    def __init__(self, out: str | os.PathLike, *, overwrite: bool = True):
        self.out = _target(out)
        self.overwrite = bool(overwrite)
        self.folder: Path | None = None
        self.kept: Path | None = None
        self._lock: int | None = None
        self._made: list[Path] = []
        self._handed_over = False

    def __enter__(self) -> "RunWriter":
        out = self.out
        if os.path.lexists(out) and (out.is_symlink() or not out.is_dir()):
            raise RunFolderError(f"--out {str(out)!r} exists and is {_kind_of(out)}, not a folder")
        try:
            missing, folder = [], out.parent
            while not os.path.lexists(folder):
                missing.append(folder)
                folder = folder.parent
            for folder in reversed(missing):
                os.mkdir(folder)
                self._made.insert(0, folder)
            self._lock = _take_lock(out)
            temporary = out.with_name(f".{out.name}.tmp-{owner_tag()}")
            os.mkdir(temporary)   # the usual mode (0777 less the umask), like the folder it becomes
            self.folder = temporary
            _ACTIVE.add(str(temporary))
        except OSError as error:
            self._end(failed=True)
            raise RunFolderError(f"--out {str(out)!r}: cannot create {str(error.filename or out)!r} "
                                 f"({error.strerror or error})") from None
        except BaseException:
            self._end(failed=True)
            raise
        return self

    def __exit__(self, kind, error, traceback) -> bool:
        self._end(failed=not self._handed_over)
        return False

    def publish(self, write: Callable[[Path], dict],
                keep: Callable[[Path, Path], Path | None] | None = None) -> dict:
        """``write(folder)`` writes the run into the temporary folder (with the files already
        there, such as the progress log) and returns its summary; the folder is then moved into
        place. Returns the summary. Where ``write`` raises ``OSError`` (the disk fills), ``keep(folder,
        out)`` keeps the trained learners somewhere and returns where (None: nowhere), and the
        one-line :class:`RunFolderError` names it."""
        if self.folder is None or self._handed_over:
            raise RuntimeError("RunWriter.publish: use it once, inside its with block")
        try:
            summary = write(self.folder)
        except OSError as error:     # leaving the block then keeps the progress log, as after any failure
            kept = None if keep is None else keep(self.folder, self.out)
            where = (f"the trained learners are kept as controller files in {str(kept)!r}" if kept is not None
                     else "the trained learners could not be kept anywhere either")
            raise RunFolderError(f"could not write the run into {str(self.out)!r} "
                                 f"({error.strerror or error}); {where}") from None
        self._handed_over = True    # from here the folder is in place, or kept and named in the error
        _publish(self.folder, self.out, self.overwrite)
        return summary

    def _end(self, failed: bool) -> None:
        if self.folder is not None:
            if failed:
                log = self.folder / "progress.csv"
                if log.is_file() and not log.is_symlink():
                    self.kept = keep_beside(log, self.out, "progress", ".csv")
                shutil.rmtree(self.folder, ignore_errors=True)
            _ACTIVE.discard(str(self.folder))
        if self._lock is not None:
            _release_lock(self._lock, _lock_path(self.out))
            self._lock = None
        if failed:
            for folder in self._made:       # the deepest first; only while empty
                with contextlib.suppress(OSError):
                    folder.rmdir()


def check_free_space(out: str | os.PathLike, needed: int) -> None:
    """Refuse (:class:`RunFolderError`) a run whose folder would not fit twice (the temporary
    folder, then the controllers kept should writing fail) in the free space of the filesystem
    that holds ``out``, before training."""
    out = Path(out)
    folder = out.parent
    while not os.path.lexists(folder) and folder != folder.parent:
        folder = folder.parent
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return
    if free < 2 * needed:
        raise RunFolderError(f"--out {str(out)!r}: the run takes about {needed / 2 ** 20:.3g} MiB and the "
                             f"filesystem of {str(folder)!r} has {free / 2 ** 20:.3g} MiB free (twice the run's "
                             f"size is needed); free some space or write the run elsewhere")
