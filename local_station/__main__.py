"""``python -m local_station``: the local station daemon, same as ``teleop-local``."""

from teleop.local_station.station import LocalStation
from teleop.shared.runtime.daemon import main_for


def main(argv: list[str] | None = None) -> int:
    return main_for("local", LocalStation, argv)


if __name__ == "__main__":
    raise SystemExit(main())
