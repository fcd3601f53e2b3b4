"""What a benchmark or a soak ran on: CPU model, cores, Python, kernel, package versions, load."""

from __future__ import annotations

import contextlib
import importlib.metadata
import os
import platform
import sys
from pathlib import Path
from typing import Any

PACKAGES = ("eclipse-zenoh", "numpy", "numba", "pymunk", "rerun-sdk", "matplotlib", "psutil")


def machine() -> dict[str, Any]:
    """The figures of this machine: ``cpu``, ``cores``, ``python``, ``kernel``, ``packages`` (versions) and more."""
    from teleop.shared.model import kernel

    model = platform.processor() or "unknown"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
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
        "bytecode_cache": not sys.flags.dont_write_bytecode,  # off under PYTHONDONTWRITEBYTECODE: ~0.15 s a start
        "kernel_mode": kernel.MODE,
    }


def machine_description() -> str:
    """One line: ``CPU, N CPUs, Python X, kernel``."""
    m = machine()
    cache = "on" if m["bytecode_cache"] else "off"
    return (f"{m['cpu']}, {m['cores']} CPUs, Python {m['python']}, {m['kernel']}; kernel {m['kernel_mode']}, "
            f"bytecode cache {cache}")  # fmt: skip
