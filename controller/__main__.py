"""``python -m controller``: the ``cablebot`` command (controller/cli.py)."""

import sys

from controller.cli import main

# (the guard: a process started by multiprocessing's spawn, e.g. a Dask worker of a study, imports
# this module again as ``__mp_main__``; it must not run the command a second time)
if __name__ == "__main__":
    sys.exit(main())
