"""Warming numba's cache (or loading the AOT build) once per process, and the AOT build itself
(``python -m teleop.shared.model.kernel [--aot]``)."""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import TextIO

import numpy as np
from teleop.shared.model.kernel._build import _AOT_EXPORTS, _SOURCE_TAG, AOT_MODULE, COLD_COMPILE_S, MODE, MODEL_DIR
from teleop.shared.model.kernel.contact import C_HEAD, W_HEAD, W_SUBSTEPS, wall_step
from teleop.shared.model.kernel.dynamics import P_N, plant_step
from teleop.shared.model.kernel.engine import H_PLANT, H_ROWS, hybrid_tick, hybrid_work_width, run_scenario
from teleop.shared.model.kernel.laws import G_HEAD, G_N, S_HEAD, coupled, law_torque, tick
from teleop.shared.model.kernel.layout import E_HEAD
from teleop.shared.model.kernel.passivity import PS_WIDTH, state_width
from teleop.shared.model.kernel.step import IO_HEAD, K_PLANT, K_ROWS, PHASE_STEPS, station_step

# -- warming the cache ---------------------------------------------------------------------

_ENTRY_POINTS = ("law_torque", "plant_step", "tick", "coupled", "wall_step")
ENGINE_COLD_COMPILE_S = 40.0  # s: a cold compile of an engine's entry point, 29-68 s measured on the 2-core VM
_warm_lock = threading.Lock()
_warmed: set[str] = set()  # what warm, warm_engine, warm_hybrid and warm_step did in this process
_checked = False


def _cache_is_cold(names: Sequence[str] = _ENTRY_POINTS) -> bool | None:
    """Whether numba's cache lacks any of ``names`` (None: cannot tell, numba's internals changed)."""
    try:
        return any(not globals()[name]._cache._cache_file._load_index() for name in names)
    except Exception:  # noqa: BLE001 - private numba API: any failure means "unknown"
        return None


def _compile_if_cold() -> None:
    """:func:`warm` when numba's cache lacks an entry point (a first run compiles up front, with its
    notice); with a warm cache nothing: each function loads on its first call (a station, which
    must not load code mid-tick, calls :func:`warm` itself)."""
    global _checked
    if _checked or "kernel" in _warmed or MODE != "jit":
        return
    _checked = True
    if _cache_is_cold() is not False:
        warm()


def _warm_once(what: str, notice: str, names: Sequence[str], run: Callable[[], None], stream: TextIO | None) -> float:
    """``run()`` (calls compiling ``names``, or loading them from numba's cache) once per process under
    the lock; seconds taken, 0 without the JIT. First ``notice`` on ``stream`` (stderr by default) when
    the cache is cold, or after 0.5 s when its state cannot be read."""
    if what in _warmed or MODE != "jit":
        return 0.0
    with _warm_lock:
        if what in _warmed:
            return 0.0
        stream = sys.stderr if stream is None else stream
        cold = _cache_is_cold(names)
        timer = None
        if cold:
            print(notice, file=stream, flush=True)
        elif cold is None:  # cannot tell: say so only if it takes long
            timer = threading.Timer(0.5, lambda: print(notice, file=stream, flush=True))
            timer.daemon = True
            timer.start()
        start = time.perf_counter()
        run()
        if timer is not None:
            timer.cancel()
        _warmed.add(what)
        return time.perf_counter() - start


def _zeros(*shape: int) -> np.ndarray:
    return np.zeros(shape)


def _run_stations_entries() -> None:
    """Each station entry point once, for n = 2 (the compiled code serves every n; values do not matter)."""
    n, dt = 2, 1e-3
    plant, gains, wall = _zeros(2 + 5 + n), _zeros(G_HEAD + n + 5), _zeros(W_HEAD + n)  # p = 5
    plant[P_N] = gains[G_N] = n
    wall[W_SUBSTEPS] = 1.0
    x, out = _zeros(6 * n), _zeros(2 * n + 1)
    law_torque(gains, x, out)
    tick(plant, gains, x, dt, out)
    plant_step(plant, x, _zeros(n), dt)
    coupled(gains, gains, _zeros(S_HEAD + 3 * n), x, 0.5, _zeros(3 * n + 3))
    wall_step(plant, wall, x, _zeros(n), dt, _zeros(C_HEAD + n))


def warm(stream: TextIO | None = None) -> float:
    """Compile the stations' entry points (or load them from numba's cache) once per process; seconds
    taken. A cold cache first says ``compiling the numba kernel (first run, ~N s)...`` on ``stream``."""
    notice = f"compiling the numba kernel (first run, ~{COLD_COMPILE_S:.0f} s)..."
    return _warm_once("kernel", notice, _ENTRY_POINTS, _run_stations_entries, stream)


def _run_engine() -> None:
    n = 2
    plants, rows = _zeros(2, 2 + 5 + n), _zeros(2, E_HEAD + 8 * n + PS_WIDTH)
    plants[:, P_N] = n
    none = np.zeros((1, 2), dtype=np.int64)
    run_scenario(0, 1e-3, plants, rows, rows, rows, rows, rows[0], rows[0], rows[0], none, none,
                 _zeros(0, 14 * n + 4), _zeros(0, 13 * n + 6), _zeros(2, state_width(n)))  # fmt: skip


def warm_engine(stream: TextIO | None = None) -> float:
    """As :func:`warm` for :func:`run_scenario` alone (a run of no ticks), with ``compiling the numba
    kernel engine (first run, up to ~N s)...``."""
    notice = f"compiling the numba kernel engine (first run, up to ~{ENGINE_COLD_COMPILE_S:.0f} s)..."
    return _warm_once("engine", notice, ("run_scenario",), _run_engine, stream)


def _run_hybrid() -> None:
    n = 2
    params = _zeros(H_ROWS, E_HEAD + 8 * n + PS_WIDTH)
    params[H_PLANT : H_PLANT + 2, P_N] = n
    hybrid_tick(0, 0, 1e-3, params, np.zeros((2, 2), dtype=np.int64), _zeros(1, 14 * n + 4), _zeros(1, 13 * n + 6),
                _zeros(2, state_width(n)), _zeros(2, 1), _zeros(2, hybrid_work_width(n)), _zeros(2, 4, n + 3),
                _zeros(4 * n + 2))  # fmt: skip


def warm_hybrid(stream: TextIO | None = None) -> float:
    """As :func:`warm` for :func:`hybrid_tick` alone (tick 0 of a run of no ticks), with ``compiling
    the numba hybrid engine (first run, up to ~N s)...``."""
    notice = f"compiling the numba hybrid engine (first run, up to ~{ENGINE_COLD_COMPILE_S:.0f} s)..."
    return _warm_once("hybrid", notice, ("hybrid_tick",), _run_hybrid, stream)


def _run_step() -> None:
    n = 2
    params = _zeros(K_ROWS, E_HEAD + 8 * n + PS_WIDTH)
    params[K_PLANT, P_N] = n
    station_step(0.0, 1e-3, 0, PHASE_STEPS, params, _zeros(state_width(n)), _zeros(1), _zeros(1, n + 3),
                 _zeros(0, 8 + 3 * n), _zeros(1, 1), 0, _zeros(IO_HEAD + 4 * n + 2))  # fmt: skip


def warm_step(stream: TextIO | None = None) -> float:
    """As :func:`warm` for :func:`~teleop.shared.model.kernel.step.station_step` alone (it only counts
    steps), with ``compiling the numba station step (first run, up to ~N s)...``."""
    notice = f"compiling the numba station step (first run, up to ~{ENGINE_COLD_COMPILE_S:.0f} s)..."
    return _warm_once("step", notice, ("station_step",), _run_step, stream)


# -- the AOT build -------------------------------------------------------------------------


def build_aot(stream: TextIO | None = None) -> str:
    """Compile every entry point ahead of time (numba.pycc, for this CPU) into :data:`AOT_MODULE` beside
    this file, tagged with :func:`_source_tag`; the path written. A process then imports it instead of
    numba (~0.4 ms instead of ~1 s). Needs numba, a C compiler and a JIT process; ~40 s on the 2-core VM."""
    if MODE != "jit":
        raise RuntimeError(
            f"build_aot needs numba's JIT in this process (the kernel runs {MODE!r}; set TELEOP_NO_AOT=1)"
        )
    import tempfile

    from numba.pycc import CC

    stream = sys.stderr if stream is None else stream
    print("compiling the kernel ahead of time (~40 s)...", file=stream, flush=True)
    name = AOT_MODULE.rsplit(".", 1)[1]
    here = MODEL_DIR  # the build lies beside the package, where AOT_MODULE names it
    tag = _SOURCE_TAG

    def source_tag() -> int:
        return tag

    with tempfile.TemporaryDirectory(dir=here) as tmp:
        cc = CC(name)
        cc.output_dir = tmp
        cc.target_cpu = "host"
        cc.verbose = False
        cc.export("source_tag", "i8()")(source_tag)
        for entry, (signature, func) in _AOT_EXPORTS.items():
            cc.export(entry, signature)(func)
        cc.compile()
        (built,) = (f for f in os.listdir(tmp) if f.startswith(name + ".") and f.endswith((".so", ".pyd")))
        target = os.path.join(here, built)
        os.replace(os.path.join(tmp, built), target)  # atomic: a concurrent import sees the old build or the new
    return target


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m teleop.shared.model.kernel [--aot]``: warm numba's cache, or build the AOT module
    (``--aot``; falls back to warming the cache when it cannot be built)."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args not in ([], ["--aot"]):
        print("usage: python -m teleop.shared.model.kernel [--aot]", file=sys.stderr)
        return 2
    if args:
        if MODE == "aot":
            print("kernel: the AOT build is up to date")
            return 0
        if MODE == "jit":  # no build, or one from another source: build it in this (JIT) process
            try:
                print(f"kernel: built {build_aot()}")
                return 0  # the next process loads the build: this one's JIT cache is not needed
            except Exception as exc:  # noqa: BLE001 - no C compiler, no numba.pycc: the JIT cache still serves
                print(f"kernel: no AOT build ({type(exc).__name__}: {exc}); warming numba's cache instead",
                      file=sys.stderr)  # fmt: skip
        else:
            print("kernel: plain Python (numba absent or TELEOP_NO_NUMBA set): nothing to build", file=sys.stderr)
    seconds = warm()
    engine = warm_engine()
    print(f"kernel: {MODE}, warm {seconds:.3f} s, engine {engine:.3f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
