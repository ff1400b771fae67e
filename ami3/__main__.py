"""``python -m ami3``: the ami3 command line."""

import sys

from ami3.cli import main

if __name__ == "__main__":
    sys.exit(main())
