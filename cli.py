"""`gwdata` from a checkout: ``python cli.py ...`` runs the same command line as the installed console script.

The commands live in :mod:`gwdata.commands` (one module each); this file only re-exports the group so that the
repository's top level keeps its entry point without installing a bare ``cli`` module.
"""

from gwdata.commands import cli, main

__all__ = ["cli", "main"]

if __name__ == "__main__":
    main()
