"""``python -m teleop.shared.runtime.telemetry --worker``: the :class:`.worker.ProcessSink` worker
(reads a header line and frames on stdin until EOF; see :mod:`.worker`)."""

from teleop.shared.runtime.telemetry.worker import main

if __name__ == "__main__":
    raise SystemExit(main())
