"""``python -m gwdata.commands``: the same command line as the ``gwdata`` console script."""

from . import main

main()
