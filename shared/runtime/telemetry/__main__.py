"""``python -m teleop.shared.runtime.telemetry --worker``: the :class:`.worker.ProcessSink` worker
(reads a header line and frames on stdin until EOF; see :mod:`.worker`)."""

import sys

from teleop.shared.runtime.telemetry.worker import main

if __name__ == "__main__":
    if sys.argv[1:] == ["--worker"]:
        raise SystemExit(main())
    print("usage: python -m teleop.shared.runtime.telemetry --worker  (the ProcessSink worker; reads stdin)",
          file=sys.stderr)  # fmt: skip
    raise SystemExit(2)
