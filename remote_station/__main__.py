"""``python -m remote_station``: the remote station daemon, same as ``teleop-remote``."""

from teleop.shared.runtime.early_signals import lean_process, stop_at_once

stop_at_once("teleop-remote")  # first: a SIGTERM during the imports below is a clean stop (exit 0), not -15
lean_process()  # before numpy: what --lock-memory would pin and the station never uses

from teleop.remote_station.station import compiled_station  # noqa: E402
from teleop.shared.runtime.daemon import main_for  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    return main_for("remote", argv, station_factory=compiled_station)


if __name__ == "__main__":
    raise SystemExit(main())
