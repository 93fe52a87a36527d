"""The package's version, the one place it is written (the root exposes it as ``chaos_naf.__version__``)."""
from __future__ import annotations

__all__ = ["__version__"]

__version__ = "0.1.0"
