"""``python -m remote_station``: the remote station daemon, same as ``teleop-remote``."""

from teleop.remote_station.station import RemoteStation
from teleop.shared.runtime.daemon import main_for


def main(argv: list[str] | None = None) -> int:
    return main_for("remote", RemoteStation, argv)


if __name__ == "__main__":
    raise SystemExit(main())
