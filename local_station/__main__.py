"""``python -m local_station``: the local (master) station daemon, same as ``teleop-local``."""

from shared.daemon import main_for


def main(argv: list[str] | None = None) -> int:
    return main_for("local", argv)


if __name__ == "__main__":
    raise SystemExit(main())
