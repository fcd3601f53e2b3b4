"""``python -m teleop.shared.model.kernel [--aot]``: warm numba's cache, or build the AOT module."""

import sys

from teleop.shared.model.kernel.warming import main

sys.exit(main())
