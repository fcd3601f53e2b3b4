"""The compiled kernel: chain dynamics, the control laws, the wall and the station's state machine on
packed float64 arrays, one module for each (:mod:`.dynamics`, :mod:`.laws`, :mod:`.contact`,
:mod:`.station`, the passivity layer in :mod:`.passivity`; the simulator's runs in :mod:`.engine`, the ``pack_*`` functions in :mod:`.packing`,
warming and the AOT build in :mod:`.warming`, how it runs in :mod:`._build`). This package re-exports
them: callers write ``kernel.NAME``.

The maths of :mod:`teleop.shared.model.chain` and :mod:`teleop.shared.model.laws` for n joints, in
the subset of Python numba compiles; how it runs (AOT build, JIT, plain Python) and why is in
docs/ARCHITECTURE.md, the dynamics in docs/PAPER.md ("n joints"). Everything travels in a few flat
arrays (offsets ``P_*``, ``G_*``, ...; built by the ``pack_*`` functions):

* ``plant`` (:func:`pack_plant`): ``[n, gravity, Theta (p), friction (n)]``, p = n (n + 3) / 2.
* ``gains`` (:func:`pack_gains`): the law's kind, n, gravity, its gains, a torque-limit flag, the
  limits (n) and the nominal Theta0 (p).
* ``x`` (:func:`pack_state`, 6 n): ``[q, dq, e, de, w0, tau_extra]`` (rad, rad/s, rad, rad/s,
  N m, N m: the torque added to the law's before the plant step).
* ``out`` (2 n + 1): ``[tau (n), s (n), saturated]``, written by the law.

Threads: the kernel functions touch nothing but their array arguments (the caller's thread owns
those); :func:`warm` runs once under a lock, and its only helper thread (a timer, used when the
cache state cannot be read) does nothing but print the notice.
"""

# ruff: noqa: F401, F403, F405 (a re-exporting package: every name its modules define)
from teleop.shared.model.kernel._build import (
    _AOT_EXPORTS,
    _SOURCE_TAG,
    AOT_MODULE,
    COLD_COMPILE_S,
    COMPILED,
    MODE,
    _load_aot,
    _source_tag,
)
from teleop.shared.model.kernel.contact import *
from teleop.shared.model.kernel.dynamics import *
from teleop.shared.model.kernel.engine import *
from teleop.shared.model.kernel.laws import *
from teleop.shared.model.kernel.laws import _clamp, _regularised_power, _signed_power, _smooth_signed_power
from teleop.shared.model.kernel.layout import *
from teleop.shared.model.kernel.link import *
from teleop.shared.model.kernel.packing import *
from teleop.shared.model.kernel.passivity import *
from teleop.shared.model.kernel.station import *
from teleop.shared.model.kernel.step import *
from teleop.shared.model.kernel.warming import *
from teleop.shared.model.kernel.warming import _cache_is_cold, _compile_if_cold, _warmed

__all__ = [
    "COMPILED",
    "COLD_COMPILE_S",
    "MODE",
    "HOLD",
    "LAW1",
    "LAW2",
    "PDD",
    "law_torque",
    "coupled",
    "pack_gains",
    "pack_plant",
    "pack_safety",
    "pack_wall",
    "pack_state",
    "plant_step",
    "tick",
    "wall_step",
    "run_scenario",
    "warm",
    "warm_engine",
    "warm_hybrid",
    "hybrid_tick",
    "station_step",
    "warm_step",
]
