"""``python -m teleop.tools.soak``: the same as ``teleop-soak`` (and the probe child it starts)."""

from teleop.tools.soak.run import main

raise SystemExit(main())
