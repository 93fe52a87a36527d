"""What made a stored result, as the keys of the result store (:mod:`chaos_naf.runs.store`) see
it: the package's source and the libraries.

* :func:`wing_sources` names the modules of the ground floor and the method wings
  (``chaos_naf/base``, ``chaos_naf/paper``, ``chaos_naf/ours``), package-relative;
* :func:`source_digest` hashes the bytes of package modules, read once per process: the code that
  runs is the code that was imported, so an edit made while a process runs must not give its
  results the edited code's key;
* :func:`library_versions` records the versions of the libraries a result depends on (from the
  installed distributions), Python's, and the machine's architecture.
"""
from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import platform
import sys
from pathlib import Path
from typing import Sequence

__all__ = ["PACKAGE", "wing_sources", "source_digest", "library_versions"]

#: The folder of the ``chaos_naf`` package.
PACKAGE = Path(__file__).resolve().parent.parent


def wing_sources(excluding: Sequence[str] = ()) -> tuple[str, ...]:
    """The modules of the ground floor and both method wings, package-relative
    (``base/files.py``, ``paper/algorithm.py``, ...), sorted, without those of ``excluding``."""
    return tuple(sorted(name for wing in ("base", "paper", "ours") for p in (PACKAGE / wing).glob("*.py")
                        if (name := p.relative_to(PACKAGE).as_posix()) not in excluding))


@functools.lru_cache(maxsize=None)
def source_digest(names: tuple[str, ...]) -> str:
    """sha256 over the names and bytes of the package modules ``names`` (package-relative paths),
    in order, each module read once per process (the first digest that names it)."""
    digest = hashlib.sha256()
    for name in names:
        digest.update(name.encode())
        digest.update(_module_digest(name).encode())
    return digest.hexdigest()


@functools.lru_cache(maxsize=None)
def _module_digest(name: str) -> str:
    return hashlib.sha256((PACKAGE / name).read_bytes()).hexdigest()


def library_versions(libraries: Sequence[str]) -> dict:
    """Python's implementation and version, the machine's architecture, and the installed version
    of each distribution of ``libraries`` (None where it is not installed)."""
    versions = {"python": platform.python_implementation() + " " + sys.version.split()[0],
                "machine": platform.machine()}
    for name in libraries:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions
