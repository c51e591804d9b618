"""``python -m tifusion``: the same command line as the ``tifusion`` script."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
