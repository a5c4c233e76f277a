"""`python -m ecmfate ...`: the command line without relying on the `ecmfate` script being on PATH
(the workflow's rules call the package this way, with the interpreter that runs Snakemake)."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
