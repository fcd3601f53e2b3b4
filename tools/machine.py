"""What a benchmark or a soak ran on: CPU model, cores, Python, kernel, package versions, load."""

from __future__ import annotations

import importlib.metadata
import os
import platform
from pathlib import Path
from typing import Any

PACKAGES = ("eclipse-zenoh", "numpy", "pymunk", "rerun-sdk", "matplotlib", "psutil")


def machine() -> dict[str, Any]:
    model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions = {}
    for pkg in PACKAGES:
        try:
            versions[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            versions[pkg] = "-"
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "kernel": f"{platform.system()} {platform.release()}",
        "packages": versions,
        "loadavg": [round(x, 2) for x in os.getloadavg()],
    }


def machine_description() -> str:
    """One line: ``CPU, N CPUs, Python X, kernel``."""
    m = machine()
    return f"{m['cpu']}, {m['cores']} CPUs, Python {m['python']}, {m['kernel']}"
