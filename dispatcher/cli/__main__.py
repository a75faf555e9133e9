"""``python -m dispatcher.cli``: the ``pitdispatch`` console script without the script."""

import sys

from dispatcher.cli import main

if __name__ == "__main__":
    sys.exit(main())
