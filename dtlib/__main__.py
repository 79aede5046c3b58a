"""`python -m dtlib <command> ...`: the command line of `dtlib.cli`."""

import sys

from dtlib.cli import main

if __name__ == "__main__":
    sys.exit(main())
