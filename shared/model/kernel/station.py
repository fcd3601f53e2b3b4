"""One station's state machine, compiled: the link's bookkeeping, the coupling's modes, holds and
ramps, the safety reflexes, the operator, the disturbance, the plant step and the trace row (the
state ``st``, offsets ``V_*``; the side's parameters ``cp``, offsets ``E_*``)."""

from __future__ import annotations

import math

import numpy as np
from teleop.shared.model.kernel._build import _jit
from teleop.shared.model.kernel.contact import C_FX, C_FY, C_HEAD, _wall_step, _wall_ws
from teleop.shared.model.kernel.dynamics import FD_WS_EXTRA, _plant_step
from teleop.shared.model.kernel.laws import _coupled, _finite
from teleop.shared.model.kernel.layout import (
    COUPLED,
    D_ON_LOCAL,
    D_PULSES,
    D_W,
    D_W0,
    E_AUTO,
    E_BACKOFF,
    E_BACKOFF_FACTOR,
    E_COORDINATION,
    E_HEAD,
    E_HISTORY,
    E_HORIZON,
    E_LINK_TIMEOUT,
    E_MAX_AUTO,
    E_MAX_STRETCH,
    E_RAMP_TIME,
    E_REARM_AFTER,
    E_STARTUP_TOL,
    E_WALL,
    HOLDING,
    O_B,
    O_EXTERNAL,
    O_HEAD,
    O_K,
    O_K_H,
    O_POINTS,
    O_REPEAT,
    PLANT_WALL,
    R_COORDINATION,
    R_FAULT,
    R_NEW_SESSION,
    R_PEER_DEAD,
    R_PEER_HOLD,
    R_POSITION,
    R_STALL,
    R_TIMEOUT,
    R_VELOCITY,
    RAMPING,
    V_ALPHA,
    V_AUTO_REARMS,
    V_BLOCKING,
    V_CAUSE,
    V_FAULTS,
    V_FRESH,
    V_HEAD,
    V_HISTORY,
    V_HOLDS,
    V_LAST_HOLD,
    V_LAST_TRIP_CAUSE,
    V_LAST_TRIP_T,
    V_LATCHED,
    V_MODE,
    V_NEW_SESSIONS,
    V_NEWEST_T,
    V_OVER_SPEED,
    V_PEER_ALIVE,
    V_PEER_DEATHS,
    V_PEER_DELAY,
    V_PEER_HOLD,
    V_PEER_MODE,
    V_PEER_WAS_ALIVE,
    V_RAMP,
    V_REASONS,
    V_SESSIONS_SEEN,
    V_STALLS,
    V_TLAST,
    V_TOP,
    V_TPREV,
    V_TRIPPED_AT,
    V_TRIPS,
    V_VELOCITY_TRIPS,
    WAITING,
)
from teleop.shared.model.kernel.link import _receive
from teleop.shared.model.kernel.passivity import (
    PS_ON,
    _passivity,
    _passivity_row,
    passivity_at,
    passivity_ws,
)

# -- the station ---------------------------------------------------------------------------
# The arrays are packed by teleop.shared.core.kernel_engine, which says what each mirrors.


@_jit
def _enter_hold(st: np.ndarray, reason: int) -> None:
    """PeerCoupling._enter_hold."""
    mode = st[V_MODE]
    if mode == RAMPING or mode == COUPLED:
        st[V_HOLDS] += 1.0
        st[V_REASONS + reason] += 1.0
        st[V_LAST_HOLD] = reason
    st[V_MODE] = HOLDING if mode != WAITING else WAITING
    st[V_ALPHA] = 0.0
    st[V_FRESH] = math.nan
    st[V_HISTORY] = 0.0


@_jit
def _reflex(st: np.ndarray, t: float, cause: int) -> None:
    """PeerCoupling._reflex: latch (ReflexLatch.trip, a new trip only when not latched) and hold."""
    if st[V_LATCHED] == 0.0:
        st[V_LATCHED] = 1.0
        st[V_TRIPPED_AT] = t
        st[V_TRIPS + cause] += 1.0
        st[V_LAST_TRIP_T] = t
        st[V_LAST_TRIP_CAUSE] = cause
    st[V_CAUSE] = cause
    _enter_hold(st, cause)


@_jit
def _fault(st: np.ndarray) -> None:
    """PeerCoupling.fault: a non-finite value in a step."""
    st[V_FAULTS] += 1.0
    t = st[V_TPREV]
    _reflex(st, t if t == t else 0.0, R_FAULT)


@_jit
def _peer_error(st: np.ndarray, n: int, q: np.ndarray) -> float:
    """max_i |peer_q_i - q_i| as Python's max over them (the first of equals, NaN as it orders)."""
    err = abs(st[V_HEAD] - q[0])
    for i in range(1, n):
        v = abs(st[V_HEAD + i] - q[i])
        if v > err:
            err = v
    return err


@_jit
def _blocking(st: np.ndarray, cp: np.ndarray, n: int, t: float, q: np.ndarray, dq: np.ndarray) -> int:
    """PeerCoupling._blocking: the hold-reason code of what blocks, 0 for none."""
    if st[V_LATCHED] != 0.0:  # ReflexLatch.auto_rearm_due
        due = False
        if cp[E_AUTO] != 0.0 and st[V_AUTO_REARMS] < cp[E_MAX_AUTO]:
            backoff = cp[E_BACKOFF] * cp[E_BACKOFF_FACTOR] ** st[V_AUTO_REARMS]
            if not t - st[V_TRIPPED_AT] < backoff:
                st[V_LATCHED] = 0.0
                st[V_AUTO_REARMS] += 1.0
                due = True
        if not due:
            cause = int(st[V_CAUSE])
            _enter_hold(st, cause)
            return cause
    v0 = E_HEAD
    for i in range(n):
        if q[i] < cp[v0 + n + i] or q[i] > cp[v0 + 2 * n + i]:
            _reflex(st, t, R_POSITION)
            return R_POSITION
    if st[V_PEER_ALIVE] == 0.0:  # the peer's liveliness token vanished
        if st[V_PEER_WAS_ALIVE] != 0.0:
            st[V_PEER_DEATHS] += 1.0
        st[V_PEER_WAS_ALIVE] = 0.0
        _enter_hold(st, R_PEER_DEAD)
        return R_PEER_DEAD
    st[V_PEER_WAS_ALIVE] = 1.0
    if st[V_HISTORY] == 0.0:
        age = math.inf if st[V_TOP] < 0.0 else t - st[V_NEWEST_T]
        if age > cp[E_LINK_TIMEOUT]:
            if st[V_MODE] != WAITING:
                _enter_hold(st, R_TIMEOUT)
            st[V_FRESH] = math.nan
            return R_TIMEOUT
    over = False  # not _velocity_ok: the peer's velocity or this arm's
    for i in range(n):
        if abs(st[V_HEAD + n + i]) > cp[v0 + i] or abs(dq[i]) > cp[v0 + i]:
            over = True
    if over and st[V_OVER_SPEED] == 0.0:
        st[V_VELOCITY_TRIPS] += 1.0
    st[V_OVER_SPEED] = 1.0 if over else 0.0
    if over:
        _reflex(st, t, R_VELOCITY)
        return R_VELOCITY
    if st[V_MODE] == COUPLED and _peer_error(st, n, q) > cp[E_COORDINATION]:
        _reflex(st, t, R_COORDINATION)
        return R_COORDINATION
    return 0


@_jit
def _update(st: np.ndarray, cp: np.ndarray, n: int, t: float, q: np.ndarray, dq: np.ndarray) -> float:
    """PeerCoupling.update: the law's blend weight."""
    t_prev = st[V_TPREV]
    st[V_TPREV] = t
    if t_prev == t_prev and t - t_prev > cp[E_LINK_TIMEOUT]:
        st[V_STALLS] += 1.0
        _enter_hold(st, R_STALL)
    if st[V_NEW_SESSIONS] != st[V_SESSIONS_SEEN]:  # the peer restarted (receive reset the estimate): re-arm
        st[V_SESSIONS_SEEN] = st[V_NEW_SESSIONS]
        _enter_hold(st, R_NEW_SESSION)
    history = st[V_HISTORY] != 0.0 and st[V_TOP] < 0.0 and t <= cp[E_HORIZON]
    st[V_HISTORY] = 1.0 if history else 0.0
    blocking = _blocking(st, cp, n, t, q, dq)
    st[V_BLOCKING] = blocking
    if blocking != 0:
        return 0.0
    if st[V_HISTORY] != 0.0:
        return st[V_ALPHA]
    if st[V_FRESH] != st[V_FRESH]:
        st[V_FRESH] = t
    if st[V_PEER_MODE] == HOLDING and st[V_PEER_HOLD] != 0.0:  # peer_holds
        if st[V_MODE] == RAMPING or st[V_MODE] == COUPLED:
            _enter_hold(st, R_PEER_HOLD)
            st[V_FRESH] = t
        return 0.0
    mode = st[V_MODE]
    ramp_time = cp[E_RAMP_TIME]
    if mode == WAITING or mode == HOLDING:
        if t - st[V_FRESH] >= cp[E_REARM_AFTER]:
            st[V_MODE] = RAMPING
            st[V_RAMP] = 0.0
        else:
            return 0.0
    elif mode == RAMPING and t_prev == t_prev:
        step = (t - t_prev) / ramp_time if ramp_time > 0.0 else 1.0
        tol = cp[E_STARTUP_TOL]  # _ramp_rate
        err = _peer_error(st, n, q)
        rate = 1.0
        if err > tol:
            lo, r = 1.0 / cp[E_MAX_STRETCH], tol / err
            rate = r if r > lo else lo
        st[V_RAMP] += step * rate
    if st[V_MODE] == RAMPING:
        ramp = st[V_RAMP] if ramp_time > 0.0 else 1.0
        if ramp >= 1.0:
            st[V_MODE] = COUPLED
            st[V_ALPHA] = 1.0
        else:
            st[V_ALPHA] = ramp * ramp * (3.0 - 2.0 * ramp)
    return st[V_ALPHA]


@_jit
def _sinusoids(d: np.ndarray, i0: int, t: float) -> float:
    """signals.Sinusoids at t: ``d[i0]`` the offset, ``d[i0 + 1]`` the number of terms, then (a, omega, phase)."""
    value = d[i0]
    for k in range(int(d[i0 + 1])):
        j = i0 + 2 + 3 * k
        value += d[j] * math.sin(d[j + 1] * t + d[j + 2])
    return value


@_jit
def _station_sample(k: int, t: float, dt: float, n: int, side: int, st: np.ndarray, cp: np.ndarray,
                    gains: np.ndarray, hold: np.ndarray, safety: np.ndarray, dist: np.ndarray, op: np.ndarray,
                    arr: np.ndarray, cur: int, peer_rows: np.ndarray, peer_hold: np.ndarray, xp: np.ndarray,
                    xc: np.ndarray, cout: np.ndarray, dts: np.ndarray, dqs: np.ndarray, rts: np.ndarray,
                    rvs: np.ndarray, ws: np.ndarray) -> int:  # fmt: skip
    """Station.step of one side at tick k (t = k dt) up to the plant step: the arrivals received, ``xp``
    sampled, the coupling updated, the applied torque (``cout``), the operator's torque, the
    disturbance, the set-point and the net torque, into the side's work row ``ws`` (:func:`_ws_width`).
    Returns the arrivals cursor. The parts of a tick take the row, not its slices: each array
    argument is a struct of 7 fields, and passing the slices cost the kernel engine ~8 %.
    """
    while cur < arr.shape[0] and arr[cur, 1] < k:  # what the peer released at tick k - 1
        _receive(st, cp, n, t, dt, arr[cur, 0], arr[cur, 1], peer_rows, peer_hold, dts, dqs, rts, rvs, ws[:1])
        cur += 1
    _station_forces(t, n, side, st, cp, gains, hold, safety, dist, op, xp, xc, cout, ws)
    return cur


@_jit
def _station_forces(t: float, n: int, side: int, st: np.ndarray, cp: np.ndarray, gains: np.ndarray,
                    hold: np.ndarray, safety: np.ndarray, dist: np.ndarray, op: np.ndarray, xp: np.ndarray,
                    xc: np.ndarray, cout: np.ndarray, ws: np.ndarray) -> None:  # fmt: skip
    """Station.step at t after the receive, up to the plant step: ``xp`` sampled, the coupling
    updated, the applied torque (``cout``), the operator's torque, the disturbance, the set-point and
    the net torque, into the side's work row ``ws`` (:func:`_ws_width`)."""
    q, dq, extra = ws[1 : 1 + n], ws[1 + n : 1 + 2 * n], ws[1 + 2 * n : 1 + 3 * n]
    w, net, target = ws[1 + 3 * n : 1 + 4 * n], ws[1 + 4 * n : 1 + 5 * n], ws[1 + 5 * n : 1 + 6 * n]
    scratch = ws[1 + 6 * n :]
    for i in range(n):
        q[i] = xp[i]
        dq[i] = xp[n + i]
    alpha = _update(st, cp, n, t, q, dq)
    on_side = dist[D_ON_LOCAL + side] != 0.0
    w0 = _sinusoids(dist, int(dist[D_W0]), t) if on_side else 0.0
    h = V_HEAD
    for i in range(n):
        xc[i] = q[i]
        xc[n + i] = dq[i]
        xc[2 * n + i] = st[h + i]
        xc[3 * n + i] = st[h + n + i]
        xc[4 * n + i] = w0
    _coupled(gains, hold, safety, xc, alpha, cout, scratch)
    if cout[3 * n + 2] != 0.0:
        _fault(st)
    if cp[passivity_at(n) + PS_ON] != 0.0:  # the passivity layer (issue 27): the observer, the damping
        _passivity(st, cp, gains, safety, n, xc, cout, scratch)
    for i in range(n):
        extra[i] = 0.0
        target[i] = math.nan
    if side == 0:  # the operator (operator_torque: the script, then spring_torque)
        points = int(op[O_POINTS])
        p0 = O_HEAD + 2 * n
        if op[O_EXTERNAL] != 0.0:  # the external operator's set-point (NaN: none, no torque)
            if op[p0] == op[p0]:
                for i in range(n):
                    target[i] = op[p0 + i]
                    v = (op[O_K] * (target[i] - q[i]) - op[O_B] * dq[i] + op[O_HEAD + i]) - op[O_K_H] * cout[n + i]
                    lim = op[O_HEAD + n + i]
                    v = v if v < lim else lim
                    extra[i] = v if v > -lim else -lim
        elif points > 0 and not t < op[p0]:
            ts = t
            if op[O_REPEAT] > 0.0:
                ts = op[p0] + (t - op[p0]) % op[O_REPEAT]
            cur_p = 0
            for m in range(points):
                if ts >= op[p0 + m * (n + 1)]:
                    cur_p = m
                else:
                    break
            for i in range(n):
                target[i] = op[p0 + cur_p * (n + 1) + 1 + i]
                v = (op[O_K] * (target[i] - q[i]) - op[O_B] * dq[i] + op[O_HEAD + i]) - op[O_K_H] * cout[n + i]
                lim = op[O_HEAD + n + i]
                v = v if v < lim else lim  # saturate: max(-lim, min(lim, v))
                extra[i] = v if v > -lim else -lim
    base = _sinusoids(dist, int(dist[D_W]), t) if on_side else 0.0
    for i in range(n):
        w[i] = base
    p = int(dist[D_PULSES])
    for m in range(int(dist[p])):
        j = p + 1 + m * (3 + n)
        if int(dist[j]) == side and dist[j + 1] <= t < dist[j + 2]:
            for i in range(n):
                w[i] = w[i] + dist[j + 3 + i]
    ok_extra = _finite(extra, 0, n)
    ok_w = _finite(w, 0, n)
    if not (ok_extra and ok_w):
        _fault(st)
        for i in range(n):
            if not ok_extra:
                extra[i] = 0.0
            if not ok_w:
                w[i] = 0.0
    for i in range(n):
        net[i] = cout[i] + extra[i] + w[i]


@_jit
def _station_plant(dt: float, n: int, st: np.ndarray, cp: np.ndarray, plant: np.ndarray, wall: np.ndarray,
                   xp: np.ndarray, c: np.ndarray, ws: np.ndarray) -> None:  # fmt: skip
    """WallPlant.step or ModelPlant.step under ``net``: a non-finite result keeps the sampled
    position, stops the arm and counts a fault. ``ws``: :func:`_station_sample`'s."""
    q, net, scratch = ws[1 : 1 + n], ws[1 + 4 * n : 1 + 5 * n], ws[1 + 6 * n :]
    wall_on = cp[E_WALL] == PLANT_WALL
    if wall_on:
        _wall_step(plant, wall, xp, net, dt, c, scratch)
    else:
        _plant_step(plant, xp, net, dt, scratch)
    if not (_finite(xp, 0, 2 * n) and (not wall_on or _finite(c, 0, C_HEAD))):
        for i in range(n):
            xp[i] = q[i]
            xp[n + i] = 0.0
        if wall_on:
            for i in range(c.shape[0]):
                c[i] = 0.0
        _fault(st)


@_jit
def _station_row(k: int, t: float, n: int, side: int, st: np.ndarray, cp: np.ndarray, rows: np.ndarray,
                 cout: np.ndarray, c: np.ndarray, ws: np.ndarray) -> None:  # fmt: skip
    """The end of Station.step: the trace row ``rows[k]`` (the remote's contact from ``c``)."""
    h = V_HEAD
    q, dq, extra = ws[1 : 1 + n], ws[1 + n : 1 + 2 * n], ws[1 + 2 * n : 1 + 3 * n]
    w, target = ws[1 + 3 * n : 1 + 4 * n], ws[1 + 5 * n : 1 + 6 * n]
    rows[k, 0] = t
    for i in range(n):
        rows[k, 1 + i] = q[i]
        rows[k, 1 + n + i] = dq[i]
        rows[k, 1 + 2 * n + i] = cout[2 * n + i]  # e
        rows[k, 1 + 3 * n + i] = cout[i]  # tau
    if side == 0:  # local_schema: ... tau_h, w_l, s_l, q_r_seen, delay, mode, alpha, setpoint
        for i in range(n):
            rows[k, 1 + 4 * n + i] = extra[i]
            rows[k, 1 + 5 * n + i] = w[i]
            rows[k, 1 + 6 * n + i] = cout[n + i]
            rows[k, 1 + 7 * n + i] = st[h + i]
            rows[k, 4 + 8 * n + i] = target[i]  # NaN without a set-point
        j = 1 + 8 * n
    else:  # remote_schema: ... tau_e, f_contact, w_r, s_r, q_l_seen, delay, mode, alpha
        wall_on = cp[E_WALL] != 0.0
        for i in range(n):
            rows[k, 1 + 4 * n + i] = c[C_HEAD + i] if wall_on else 0.0
            rows[k, 3 + 5 * n + i] = w[i]
            rows[k, 3 + 6 * n + i] = cout[n + i]
            rows[k, 3 + 7 * n + i] = st[h + i]
        rows[k, 1 + 5 * n] = c[C_FX] if wall_on else 0.0
        rows[k, 2 + 5 * n] = c[C_FY] if wall_on else 0.0
        j = 3 + 8 * n
    rows[k, j] = st[V_PEER_DELAY]
    rows[k, j + 1] = st[V_MODE]
    rows[k, j + 2] = cout[3 * n + 1]
    _passivity_row(st, n, rows, k, j + 3 + (n if side == 0 else 0))  # then W, alpha, E_in, E_out, E_diss


@_jit
def _hold_code(st: np.ndarray) -> float:
    """PeerCoupling.hold_code: what this station tells its peer of its hold (0: not holding, or ready)."""
    return st[V_BLOCKING] if st[V_MODE] == HOLDING else 0.0


@_jit
def _ws_width(n: int) -> int:
    """A side's work row: ``[one, q, dq, extra, w, net, target]`` (1 + 6 n), then the stages' scratch."""
    return 1 + 6 * n + max(_wall_ws(n), passivity_ws(n), n * n + (FD_WS_EXTRA + 1) * n)


@_jit
def _start_side(n: int, cp: np.ndarray, st: np.ndarray, xp: np.ndarray, xc: np.ndarray) -> None:
    """A side's state before its first tick (waiting, or coupled on Theorem 2's initial history), its
    plant at (q0, dq0) in ``xp`` and the last applied torque (the hold at q0) in ``xc``."""
    v0 = E_HEAD
    for i in range(st.shape[0]):
        st[i] = 0.0
    st[V_FRESH] = st[V_TPREV] = st[V_PEER_DELAY] = st[V_TLAST] = st[V_LAST_TRIP_T] = math.nan
    st[V_PEER_MODE] = st[V_TOP] = -1.0
    st[V_PEER_ALIVE] = st[V_PEER_WAS_ALIVE] = 1.0
    for i in range(n):
        xc[5 * n + i] = cp[v0 + 5 * n + i]  # the last applied torque: the hold at q0
        xp[i] = cp[v0 + 6 * n + i]
        xp[n + i] = cp[v0 + 7 * n + i]
    if cp[E_HISTORY] != 0.0:  # Theorem 2's initial history: coupled from t = 0
        st[V_HISTORY] = 1.0
        st[V_MODE] = COUPLED
        st[V_ALPHA] = 1.0
        for i in range(n):
            st[V_HEAD + i] = cp[v0 + 3 * n + i]
            st[V_HEAD + n + i] = cp[v0 + 4 * n + i]
