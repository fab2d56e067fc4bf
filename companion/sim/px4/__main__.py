"""``python -m companion.sim.px4``: the mock PX4 process (see :mod:`companion.sim.px4.cli`)."""

import sys

from companion.sim.px4.cli import main

sys.exit(main())
