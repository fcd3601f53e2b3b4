"""The simulator's compiled runs: a whole two-station scenario (:func:`run_scenario`) and one tick
at a time with the remote plant stepped outside (:func:`hybrid_tick`, the hybrid engine)."""

from __future__ import annotations

import numpy as np
from teleop.shared.model.kernel._build import _jit, _jit_entry
from teleop.shared.model.kernel.contact import C_FX, C_FY, C_HEAD
from teleop.shared.model.kernel.dynamics import P_N
from teleop.shared.model.kernel.laws import _finite
from teleop.shared.model.kernel.layout import E_MAX_SAMPLES
from teleop.shared.model.kernel.station import (
    _fault,
    _hold_code,
    _start_side,
    _station_plant,
    _station_row,
    _station_sample,
    _ws_width,
)


@_jit_entry(
    "void(i8, f8, f8[:, :], f8[:, :], f8[:, :], f8[:, :], f8[:, :], f8[:], f8[:], f8[:], i8[:, :], i8[:, :],"
    " f8[:, :], f8[:, :], f8[:, :])"
)
def run_scenario(steps: int, dt: float, plants: np.ndarray, gains: np.ndarray, holds: np.ndarray,
                 safeties: np.ndarray, couplings: np.ndarray, wall: np.ndarray, dist: np.ndarray, op: np.ndarray,
                 to_local: np.ndarray, to_remote: np.ndarray, rows_l: np.ndarray, rows_r: np.ndarray,
                 states: np.ndarray) -> None:  # fmt: skip
    """A whole two-station run of ``steps`` ticks of dt (s), as teleop.tools.sim's stations do it.

    ``plants``, ``gains``, ``holds``, ``safeties``, ``couplings``: one row per side (local, remote;
    rows zero-padded to the longer side's length). ``to_local`` / ``to_remote`` (M, 2) int64:
    each state the peer's egress line releases, ``(sender tick, release tick)``, in release order
    (the DelayLine's schedule; received one tick later). Writes the trace rows ``rows_l``
    (steps, 14 n + 4) and ``rows_r`` (steps, 13 n + 6) and each side's final state into ``states``
    (2, ``state_width(n)``).
    """
    n = int(plants[0, P_N])
    cap = 0
    for s in range(2):
        m = int(couplings[s, E_MAX_SAMPLES]) + 2
        cap = m if m > cap else cap
    dts = np.zeros((2, cap))
    dqs = np.zeros((2, cap, n))
    rts = np.zeros((2, cap))
    rvs = np.zeros((2, cap, 1))
    xp = np.zeros((2, 6 * n))
    xc = np.zeros((2, 6 * n))
    cout = np.zeros((2, 3 * n + 3))
    c = np.zeros((2, C_HEAD + n))
    ws = np.zeros((2, _ws_width(n)))
    hold_hist = np.zeros((2, steps))
    for s in range(2):
        _start_side(n, couplings[s], states[s], xp[s], xc[s])
    _run_ticks(steps, dt, n, plants, gains, holds, safeties, couplings, wall, dist, op, to_local, to_remote, rows_l,
               rows_r, states, hold_hist, xp, xc, cout, c, dts, dqs, rts, rvs, ws)  # fmt: skip


@_jit
def _run_ticks(steps: int, dt: float, n: int, plants: np.ndarray, gains: np.ndarray, holds: np.ndarray,
               safeties: np.ndarray, couplings: np.ndarray, wall: np.ndarray, dist: np.ndarray, op: np.ndarray,
               to_local: np.ndarray, to_remote: np.ndarray, rows_l: np.ndarray, rows_r: np.ndarray,
               states: np.ndarray, hold_hist: np.ndarray, xp: np.ndarray, xc: np.ndarray, cout: np.ndarray,
               c: np.ndarray, dts: np.ndarray, dqs: np.ndarray, rts: np.ndarray, rvs: np.ndarray,
               ws: np.ndarray) -> None:  # fmt: skip
    """run_scenario's loop over the ticks, without reference counting."""
    cur_l = 0
    cur_r = 0
    # each side's rows and work arrays as views made once, outside the loop
    st_l, cp_l, g_l, ho_l = states[0], couplings[0], gains[0], holds[0]
    sa_l, pl_l, hh_l = safeties[0], plants[0], hold_hist[0]
    st_r, cp_r, g_r, ho_r = states[1], couplings[1], gains[1], holds[1]
    sa_r, pl_r, hh_r = safeties[1], plants[1], hold_hist[1]
    xp_l, xc_l, co_l, c_l, dt_l, dq_l, rt_l, rv_l = xp[0], xc[0], cout[0], c[0], dts[0], dqs[0], rts[0], rvs[0]
    xp_r, xc_r, co_r, c_r, dt_r, dq_r, rt_r, rv_r = xp[1], xc[1], cout[1], c[1], dts[1], dqs[1], rts[1], rvs[1]
    ws_l, ws_r = ws[0], ws[1]
    for k in range(steps):
        t = k * dt
        cur_l = _station_sample(k, t, dt, n, 0, st_l, cp_l, g_l, ho_l, sa_l, dist, op, to_local, cur_l, rows_r, hh_r,
                                xp_l, xc_l, co_l, dt_l, dq_l, rt_l, rv_l, ws_l)  # fmt: skip
        _station_plant(dt, n, st_l, cp_l, pl_l, wall, xp_l, c_l, ws_l)
        _station_row(k, t, n, 0, st_l, cp_l, rows_l, co_l, c_l, ws_l)
        hh_l[k] = _hold_code(st_l)
        cur_r = _station_sample(k, t, dt, n, 1, st_r, cp_r, g_r, ho_r, sa_r, dist, op, to_remote, cur_r, rows_l, hh_l,
                                xp_r, xc_r, co_r, dt_r, dq_r, rt_r, rv_r, ws_r)  # fmt: skip
        _station_plant(dt, n, st_r, cp_r, pl_r, wall, xp_r, c_r, ws_r)
        _station_row(k, t, n, 1, st_r, cp_r, rows_r, co_r, c_r, ws_r)
        hh_r[k] = _hold_code(st_r)


# -- one tick at a time, the remote plant stepped outside (the simulator's hybrid engine) --------

H_PLANT, H_GAINS, H_HOLD, H_SAFETY, H_COUPLING = 0, 2, 4, 6, 8  # hybrid_tick's params: two rows each (local, remote)
H_WALL, H_DIST, H_OP, H_ROWS = 10, 11, 12, 13  # then one row each; H_ROWS rows in all (zero-padded)


def hybrid_work_width(n: int) -> int:
    """A side's row of :func:`hybrid_tick`'s ``work``: ``[xp (6 n), xc (6 n), cout (3 n + 3), c, ws]``."""
    return 15 * n + 3 + C_HEAD + n + int(_ws_width(n))


@_jit_entry(
    "void(i8, i8, f8, f8[:, :], i8[:, :], f8[:, :], f8[:, :], f8[:, :], f8[:, :], f8[:, :], f8[:, :, :], f8[:])"
)
def hybrid_tick(k: int, steps: int, dt: float, params: np.ndarray, sched: np.ndarray, rows_l: np.ndarray,
                rows_r: np.ndarray, states: np.ndarray, hold_hist: np.ndarray, work: np.ndarray, rings: np.ndarray,
                io: np.ndarray) -> None:  # fmt: skip
    """Tick k of :func:`run_scenario`'s run, the remote plant stepped by the caller between calls.

    For k = 0 ... ``steps``: the remote's end of tick k - 1 (k > 0, from ``io``), the local's tick k
    and the remote's up to its plant step, whose link torques it leaves in ``io``. ``params``
    (:data:`H_ROWS`, width): two rows each of plants, gains, holds, safeties, couplings (the
    remote's ``E_WALL`` :data:`PLANT_EXTERNAL`), then wall, disturbances, operator. ``sched``
    (2 + M_l + M_r, 2) int64: the arrival cursors, (M_l, M_r), ``to_local``, ``to_remote``.
    ``hold_hist`` (2, steps), ``work`` (2, :func:`hybrid_work_width`), ``rings`` (2, cap, n + 3:
    ``[t, t_rate, rate, q (n)]``): zeros to start, kept between calls. ``io`` (4 n + 2): in, the
    remote's absolute link angles (rad) and rates (rad/s), the wall's force (N, world frame) and
    tau_e (N m); out, the torque on each link (N m, ``net_i - net_{i+1}``).
    """
    _hybrid_tick(k, steps, dt, params, sched, rows_l, rows_r, states, hold_hist, work, rings, io)


@_jit
def _hybrid_tick(k: int, steps: int, dt: float, params: np.ndarray, sched: np.ndarray, rows_l: np.ndarray,
                 rows_r: np.ndarray, states: np.ndarray, hold_hist: np.ndarray, work: np.ndarray, rings: np.ndarray,
                 io: np.ndarray) -> None:  # fmt: skip
    """:func:`hybrid_tick`, without reference counting."""
    if k < 0 or k > steps:  # no tick of the run: nothing to do (and no row outside the arrays)
        return
    n = int(params[H_PLANT, P_N])
    m_l, m_r = sched[1, 0], sched[1, 1]
    to_local, to_remote = sched[2 : 2 + m_l], sched[2 + m_l : 2 + m_l + m_r]
    wall, dist, op = params[H_WALL], params[H_DIST], params[H_OP]
    a, b, cc, d = 6 * n, 12 * n, 15 * n + 3, 16 * n + 3 + C_HEAD  # work: xp, xc, cout, c, ws
    xp_l, xc_l, co_l, c_l, ws_l = work[0, :a], work[0, a:b], work[0, b:cc], work[0, cc:d], work[0, d:]
    xp_r, xc_r, co_r, c_r, ws_r = work[1, :a], work[1, a:b], work[1, b:cc], work[1, cc:d], work[1, d:]
    st_l, st_r, hh_l, hh_r = states[0], states[1], hold_hist[0], hold_hist[1]
    cp_l, cp_r = params[H_COUPLING], params[H_COUPLING + 1]
    net_r = ws_r[1 + 4 * n : 1 + 5 * n]
    dts_l, dqs_l, rts_l, rvs_l = rings[0, :, 0], rings[0, :, 3:], rings[0, :, 1], rings[0, :, 2:3]
    dts_r, dqs_r, rts_r, rvs_r = rings[1, :, 0], rings[1, :, 3:], rings[1, :, 1], rings[1, :, 2:3]
    if k == 0:
        _start_side(n, cp_l, st_l, xp_l, xc_l)
        _start_side(n, cp_r, st_r, xp_r, xc_r)
    prev_a = prev_w = 0.0
    for i in range(n):  # the remote plant as the caller left it; q, dq as ArmWorld reads them: phi_i - phi_{i-1}
        xp_r[i] = io[i] - prev_a
        xp_r[n + i] = io[n + i] - prev_w
        prev_a, prev_w = io[i], io[n + i]
    c_r[C_FX] = io[2 * n]
    c_r[C_FY] = io[2 * n + 1]
    for i in range(n):
        c_r[C_HEAD + i] = io[2 * n + 2 + i]
    if k > 0:  # the end of the remote's tick k - 1
        if not _finite(xp_r, 0, 2 * n):  # station.plant_failed: counted (the plant keeps its own state)
            _fault(st_r)
        _station_row(k - 1, (k - 1) * dt, n, 1, st_r, cp_r, rows_r, co_r, c_r, ws_r)
        hh_r[k - 1] = _hold_code(st_r)
    if k >= steps:
        return
    t = k * dt
    sched[0, 0] = _station_sample(k, t, dt, n, 0, st_l, cp_l, params[H_GAINS], params[H_HOLD], params[H_SAFETY],
                                  dist, op, to_local, sched[0, 0], rows_r, hh_r, xp_l, xc_l, co_l, dts_l, dqs_l, rts_l,
                                  rvs_l, ws_l)  # fmt: skip
    _station_plant(dt, n, st_l, cp_l, params[H_PLANT], wall, xp_l, c_l, ws_l)
    _station_row(k, t, n, 0, st_l, cp_l, rows_l, co_l, c_l, ws_l)
    hh_l[k] = _hold_code(st_l)
    sched[0, 1] = _station_sample(k, t, dt, n, 1, st_r, cp_r, params[H_GAINS + 1], params[H_HOLD + 1],
                                  params[H_SAFETY + 1], dist, op, to_remote, sched[0, 1], rows_l, hh_l, xp_r, xc_r,
                                  co_r, dts_r, dqs_r, rts_r, rvs_r, ws_r)  # fmt: skip
    for i in range(n):  # the torque on each body, as ArmWorld.step applies the joint torques: tau_i - tau_{i+1}
        io[3 * n + 2 + i] = net_r[i] - (net_r[i + 1] if i + 1 < n else 0.0)
