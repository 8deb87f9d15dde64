"""``python -m services.labsim``: the simulator stand-in (see :mod:`services.labsim.node`)."""

import sys

from .node import main

sys.exit(main())
