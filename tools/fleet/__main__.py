"""``python -m teleop.tools.fleet``: the same as ``teleop-fleet``."""

from teleop.tools.fleet import main

raise SystemExit(main())
