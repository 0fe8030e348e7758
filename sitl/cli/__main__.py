"""`python -m tandem.sitl.cli`: the `tandem` command (what the process table starts)."""

import sys

from tandem.sitl.cli.main import main

sys.exit(main())
