"""``python -m teleop.tools.sweep``: the same as ``teleop-sweep``."""

from teleop.tools.sweep import main

raise SystemExit(main())
