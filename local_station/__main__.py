"""``python -m local_station``: the local station daemon, same as ``teleop-local``."""

from teleop.shared.runtime.early_signals import lean_process, stop_at_once

stop_at_once("teleop-local")  # first: a SIGTERM during the imports below is a clean stop (exit 0), not -15
lean_process()  # before numpy: what --lock-memory would pin and the station never uses

from teleop.shared.runtime.daemon import main_for  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    return main_for("local", argv)


if __name__ == "__main__":
    raise SystemExit(main())
