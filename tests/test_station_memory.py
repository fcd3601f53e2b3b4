"""A station process carries only what it uses: a running daemon (a short --duration, the
``TELEOP_DEBUG_MODULES`` hook writing its ``sys.modules`` as it ends) has not imported the
plotting, viewer, compiler or dataframe modules, and runs OpenBLAS single-threaded."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

HEAVY = ("matplotlib", "rerun", "numba", "llvmlite", "pyarrow", "pandas", "scipy", "PIL")
"""What a station never needs at run time (the telemetry worker process imports rerun, the tools
matplotlib; the kernel's AOT module needs no numba)."""

pytestmark = pytest.mark.multiprocess


@pytest.mark.parametrize(("side", "net", "viewer"), [("local", "--connect", "none"), ("remote", "--listen", "save")])
def test_a_running_station_has_not_imported_the_heavy_modules(side, net, viewer, tmp_path, free_port):
    from teleop.shared.model import kernel

    listing = tmp_path / "modules.txt"
    port = free_port()
    argv = [sys.executable, "-m", f"teleop.{side}_station", "--duration", "0.5", "--insecure", net,
            f"tcp/127.0.0.1:{port}", "--session", f"mem{port}", "--viewer",
            f"save={tmp_path / 'rec'}" if viewer == "save" else "none"]  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"} | {"TELEOP_DEBUG_MODULES": str(listing)}
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=90, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    tops = {name.split(".")[0] for name in listing.read_text().split()}
    assert "teleop" in tops and "zenoh" in tops  # it ran
    skip = {"numba", "llvmlite"} if kernel.MODE == "jit" else set()  # no AOT build here: the JIT is the kernel
    assert not (set(HEAVY) - skip) & tops, sorted((set(HEAVY) - skip) & tops)


def test_lean_process_sets_single_threaded_blas_unless_set():
    code = ("import os; from teleop.shared.runtime.early_signals import lean_process; lean_process(); "
            "import threading; print(os.environ['OPENBLAS_NUM_THREADS'], threading.stack_size())")  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    assert out.split() == ["1", str(1 << 20)]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env=env | {"OPENBLAS_NUM_THREADS": "2"}).stdout  # fmt: skip
    assert out.split()[0] == "2"
