"""teleop: real-time networked bilateral teleoperation (the repository root is this package).

The four folders install as ``teleop.shared``, ``teleop.local_station``, ``teleop.remote_station``
and ``teleop.tools`` (``pyproject.toml`` maps the package ``teleop`` onto the repository root), so
site-packages gains one top-level name and nothing generic like ``shared`` or ``tools``.
"""

from typing import Any


def __getattr__(name: str) -> Any:
    """``__version__`` on first use: importlib.metadata costs ~50 ms at start-up, and only ``--version``
    and the reports need it."""
    if name != "__version__":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        value = version("teleop")
    except PackageNotFoundError:  # a checkout without an install
        value = "0+unknown"
    globals()["__version__"] = value
    return value
