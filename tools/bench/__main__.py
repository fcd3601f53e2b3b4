"""``python -m teleop.tools.bench``: every benchmark into a markdown file (``make bench``)."""

from teleop.tools.bench.suite import main

raise SystemExit(main())
