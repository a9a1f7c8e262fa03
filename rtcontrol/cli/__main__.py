"""`python -m rtcontrol.cli ...`: the same as the `rtcontrol` console script."""

import sys

from rtcontrol.cli.main import main

sys.exit(main())
