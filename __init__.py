"""teleop: real-time networked bilateral teleoperation (the repository root is this package).

The four folders install as ``teleop.shared``, ``teleop.local_station``, ``teleop.remote_station``
and ``teleop.tools`` (``pyproject.toml`` maps the package ``teleop`` onto the repository root), so
site-packages gains one top-level name and nothing generic like ``shared`` or ``tools``.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("teleop")
except PackageNotFoundError:  # a checkout without an install
    __version__ = "0+unknown"
