import sys

from ami3.cli import main

sys.exit(main())
