"""The one station step of the daemons: everything between a station's inbox and its outbox, compiled.

:func:`station_step` runs, for one station, the same compiled parts of a tick as the simulator's
engines (:mod:`.engine`): the peer's states received (:func:`.link._receive_msg`), the coupling's
state machine with its holds, ramps and reflexes, the law and the torque path, the operator, the
disturbance (:func:`.station._station_forces`), the plant (:func:`.station._station_plant`) and the
trace row (:func:`.station._station_row`). Only what cannot be compiled stays outside: the wire, the
MAC, the emulated egress channel and a pymunk world (``E_WALL`` = :data:`PLANT_EXTERNAL`), which the
caller steps between :data:`PHASE_BEGIN` and :data:`PHASE_END`.

Missed ticks: a call at t after the last tick at ``t_last`` first runs the ``steps - 1`` missed
ticks (``steps = round((t - t_last) / dt)``, at most :data:`MAX_CATCH_UP`), each the whole state
machine, reflexes and watchdog included, on what had arrived before the gap, then the tick at t.

Arrays (float64; the caller's thread owns them all):

* ``params`` (:data:`K_ROWS`, width): the plant, gains, hold, safety, coupling, wall, disturbance
  and operator rows (zero-padded), as :mod:`teleop.shared.core.kernel_engine` packs them;
* ``st`` (:func:`~.passivity.state_width`): the station's state; ``work``
  (:func:`station_work_width`): ``[xp (6 n), xc (6 n), cout (3 n + 3), c, ws]``; ``rings`` (cap, n + 3);
* ``inbox`` (m, :data:`I_HEAD` + 3 n): one received state a row, ``[accepted (out), session, seq,
  t_sample, t_release, mode, hold, q (n), dq (n), energy in (n)]`` (the last read with the passivity
  layer on, :mod:`.passivity`);
* ``rows`` (r + 1 or more, the schema's width): the trace row goes to ``rows[r]``;
* ``io`` (:data:`IO_HEAD` + 4 n + 2): out, the hold code to send, the mode, the steps run, the
  number accepted; for an external plant, in ``[q (n), dq (n), f_contact (2), tau_e (n)]`` and out
  the net joint torque (n) at ``IO_HEAD + 3 n + 2``.
"""

from __future__ import annotations

import math

import numpy as np
from teleop.shared.model.kernel._build import _jit, _jit_entry
from teleop.shared.model.kernel.contact import C_FX, C_FY, C_HEAD
from teleop.shared.model.kernel.dynamics import P_N
from teleop.shared.model.kernel.laws import _finite
from teleop.shared.model.kernel.layout import (
    E_LINK_TIMEOUT,
    E_WALL,
    PLANT_EXTERNAL,
    R_STALL,
    V_EXPLICIT_REARMS,
    V_LATCHED,
    V_MODE,
    V_REARM,
    V_STALLS,
    V_TLAST,
    V_TPREV,
)
from teleop.shared.model.kernel.link import _receive_msg
from teleop.shared.model.kernel.station import (
    _enter_hold,
    _fault,
    _hold_code,
    _start_side,
    _station_forces,
    _station_plant,
    _station_row,
    _ws_width,
)

K_PLANT, K_GAINS, K_HOLD, K_SAFETY, K_COUPLING, K_WALL, K_DIST, K_OP, K_ROWS = range(9)
"""The rows of :func:`station_step`'s ``params``."""
I_ACCEPTED, I_SESSION, I_SEQ, I_T_SAMPLE, I_T_RELEASE, I_MODE, I_HOLD, I_HEAD = range(8)
"""The columns of an inbox row, then q (n), dq (n) and the energy in (n)."""
IO_HOLD, IO_MODE, IO_STEPS, IO_ACCEPTED, IO_HEAD = range(5)
"""``io``: what the step reports, then an external plant's state in and torque out."""
PHASE_START, PHASE_TICK, PHASE_BEGIN, PHASE_END, PHASE_CATCH_UP, PHASE_CATCH_UP_END, PHASE_STEPS, PHASE_FAULT = range(8)
"""What a call does: set the station up at (q0, dq0) (an external plant's from ``io``); a whole tick
of a compiled plant; an external plant's tick up to its step, and after it; one missed tick of an
external plant up to its step, and after it; only count the steps a tick at t must run; book a
fault reported from outside (PeerCoupling.fault)."""
MAX_CATCH_UP = 200  # plant steps per call when ticks were missed (0.2 s at 1 kHz)


def station_work_width(n: int) -> int:
    """The length of :func:`station_step`'s ``work`` for n joints."""
    return 15 * n + 3 + C_HEAD + n + int(_ws_width(n))


@_jit_entry("i8(f8, f8, i8, i8, f8[:, :], f8[:], f8[:], f8[:, :], f8[:, :], f8[:, :], i8, f8[:])")
def station_step(t: float, dt: float, side: int, phase: int, params: np.ndarray, st: np.ndarray, work: np.ndarray,
                 rings: np.ndarray, inbox: np.ndarray, rows: np.ndarray, r: int, io: np.ndarray) -> int:  # fmt: skip
    """One call of a station at station time t (s), ticks of dt (s), ``side`` 0 (local) or 1 (remote):
    what ``phase`` says (:data:`PHASE_TICK` ...; see the module doc for the arrays). Returns the
    number of inbox rows the link accepted as newest (their ``I_ACCEPTED`` set to 1.0), or with
    :data:`PHASE_STEPS` the steps a tick at t runs (missed ones included)."""
    return _station_step(t, dt, side, phase, params, st, work, rings, inbox, rows, r, io)


@_jit
def _steps(t: float, dt: float, st: np.ndarray) -> int:
    """The plant steps a tick at t runs: 1, or with ticks missed since the last one, one each (<= MAX_CATCH_UP)."""
    t_last = st[V_TLAST]
    if t_last != t_last:
        return 1
    k = int(math.floor((t - t_last) / dt + 0.5))
    return 1 if k < 1 else MAX_CATCH_UP if k > MAX_CATCH_UP else k


@_jit
def _before_the_tick(t: float, dt: float, st: np.ndarray, cp: np.ndarray) -> None:
    """Before a tick and the missed ones before it: an operator's re-arm (ReflexLatch.rearm), and a
    gap beyond ``link_timeout`` since the last tick booked as a stall (the station itself did not run:
    the missed ticks then hold, and the watchdog is not blamed for what the stall delayed)."""
    if st[V_REARM] != 0.0:
        st[V_REARM] = 0.0
        if st[V_LATCHED] != 0.0:
            st[V_LATCHED] = 0.0
            st[V_EXPLICIT_REARMS] += 1.0
    t_last = st[V_TLAST]
    if t_last == t_last and t - t_last > cp[E_LINK_TIMEOUT]:
        st[V_STALLS] += 1.0
        _enter_hold(st, R_STALL)
        st[V_TPREV] = math.nan  # booked once: the first missed tick's update does not count it again


@_jit
def _external_in(n: int, xp: np.ndarray, c: np.ndarray, io: np.ndarray) -> None:
    """An external plant's state as the caller left it in ``io``."""
    for i in range(n):
        xp[i] = io[IO_HEAD + i]
        xp[n + i] = io[IO_HEAD + n + i]
        c[C_HEAD + i] = io[IO_HEAD + 2 * n + 2 + i]
    c[C_FX] = io[IO_HEAD + 2 * n]
    c[C_FY] = io[IO_HEAD + 2 * n + 1]


@_jit
def _station_step(t: float, dt: float, side: int, phase: int, params: np.ndarray, st: np.ndarray, work: np.ndarray,
                  rings: np.ndarray, inbox: np.ndarray, rows: np.ndarray, r: int, io: np.ndarray) -> int:  # fmt: skip
    """:func:`station_step`, without reference counting."""
    n = int(params[K_PLANT, P_N])
    a, b, cc, d = 6 * n, 12 * n, 15 * n + 3, 16 * n + 3 + C_HEAD
    xp, xc, cout, c, ws = work[:a], work[a:b], work[b:cc], work[cc:d], work[d:]
    gains, hold, safety, cp = params[K_GAINS], params[K_HOLD], params[K_SAFETY], params[K_COUPLING]
    plant, wall, dist, op = params[K_PLANT], params[K_WALL], params[K_DIST], params[K_OP]
    dts, dqs, rts, rvs = rings[:, 0], rings[:, 3:], rings[:, 1], rings[:, 2:3]
    external = cp[E_WALL] == PLANT_EXTERNAL
    if phase == PHASE_STEPS:  # the first call of an external plant's tick: what comes before the missed ticks
        _before_the_tick(t, dt, st, cp)
        return _steps(t, dt, st)
    if phase == PHASE_FAULT:
        _fault(st)
        return 0
    if phase == PHASE_START:
        _start_side(n, cp, st, xp, xc)
        if external:
            _external_in(n, xp, c, io)
        return 0
    if phase == PHASE_CATCH_UP or phase == PHASE_CATCH_UP_END or phase == PHASE_END:
        _external_in(n, xp, c, io)
        if phase != PHASE_CATCH_UP and not _finite(xp, 0, 2 * n):  # after the plant's step: station.plant_failed
            _fault(st)  # counted (the plant keeps its own state)
        if phase == PHASE_CATCH_UP:
            _station_forces(t, n, side, st, cp, gains, hold, safety, dist, op, xp, xc, cout, ws)
            for i in range(n):
                io[IO_HEAD + 3 * n + 2 + i] = ws[1 + 4 * n + i]
        elif phase == PHASE_END:
            _station_row(r, t, n, side, st, cp, rows, cout, c, ws)
            st[V_TLAST] = t
            io[IO_HOLD] = _hold_code(st)
            io[IO_MODE] = st[V_MODE]
        return 0
    if phase == PHASE_TICK:
        _before_the_tick(t, dt, st, cp)
    steps = _steps(t, dt, st)
    io[IO_STEPS] = steps
    if phase == PHASE_TICK:  # the missed ticks first, each the whole step on what had arrived before them
        for j in range(1, steps):
            _station_forces(t - (steps - j) * dt, n, side, st, cp, gains, hold, safety, dist, op, xp, xc, cout, ws)
            _station_plant(dt, n, st, cp, plant, wall, xp, c, ws)
    else:  # PHASE_BEGIN: the caller ran the missed ticks (PHASE_CATCH_UP) and left the plant in io
        _external_in(n, xp, c, io)
    accepted = 0
    for m in range(inbox.shape[0]):
        row = inbox[m]
        ok = _receive_msg(st, cp, n, t, row[I_SESSION], row[I_SEQ], row[I_T_SAMPLE], row[I_T_RELEASE],
                          row[I_HEAD : I_HEAD + n], row[I_HEAD + n : I_HEAD + 2 * n], row[I_MODE], row[I_HOLD], dts,
                          dqs, rts, rvs, ws[:1], row[I_HEAD + 2 * n : I_HEAD + 3 * n])  # fmt: skip
        row[I_ACCEPTED] = 1.0 if ok else 0.0
        accepted += 1 if ok else 0
    io[IO_ACCEPTED] = accepted
    _station_forces(t, n, side, st, cp, gains, hold, safety, dist, op, xp, xc, cout, ws)
    if phase == PHASE_BEGIN:
        for i in range(n):
            io[IO_HEAD + 3 * n + 2 + i] = ws[1 + 4 * n + i]
        return accepted
    _station_plant(dt, n, st, cp, plant, wall, xp, c, ws)
    _station_row(r, t, n, side, st, cp, rows, cout, c, ws)
    st[V_TLAST] = t
    io[IO_HOLD] = _hold_code(st)
    io[IO_MODE] = st[V_MODE]
    return accepted
