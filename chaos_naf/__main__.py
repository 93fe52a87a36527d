"""``python -m chaos_naf``: the ``chaos-naf`` command line (see :mod:`chaos_naf.runs.cli`)."""
import sys

from .runs.cli import main

if __name__ == "__main__":
    sys.exit(main())
