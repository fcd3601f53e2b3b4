"""One station's state machine, compiled: the link's bookkeeping, the coupling's modes, holds and
ramps, the safety reflexes, the operator, the disturbance, the plant step and the trace row (the
state ``st``, offsets ``V_*``; the side's parameters ``cp``, offsets ``E_*``)."""

from __future__ import annotations

import math

import numpy as np
from teleop.shared.model.kernel._build import _jit
from teleop.shared.model.kernel.contact import C_FX, C_FY, C_HEAD, _wall_step, _wall_ws
from teleop.shared.model.kernel.dynamics import FD_WS_EXTRA, _plant_step
from teleop.shared.model.kernel.laws import _coupled, _coupled_ws, _finite

# -- the station ---------------------------------------------------------------------------
# The arrays are packed by teleop.shared.core.kernel_engine, which says what each mirrors.

WAITING, RAMPING, COUPLED, HOLDING = 0.0, 1.0, 2.0, 3.0  # coupling.CouplingMode
R_TIMEOUT, R_STALL, R_VELOCITY, R_POSITION, R_COORDINATION, R_FAULT, R_PEER_HOLD = 1, 4, 5, 6, 7, 8, 9
"""Hold reasons as coupling.HOLD_CODES numbers them (the code a state message carries)."""

E_LINK_TIMEOUT = 0  # coupling (per side, ``engine_coupling``): CouplingParams and SafetyParams, s / rad
E_REARM_AFTER = 1
E_RAMP_TIME = 2
E_DERIV_SPAN = 3  # StreamDerivative's window span (s, its _span)
E_DERIV_TAU = 4
E_PEER_DQ_SENT = 5  # 1.0: peer_velocity = "sent"
E_STARTUP_TOL = 6
E_MAX_STRETCH = 7
E_HISTORY = 8  # 1.0: start = "history" (coupled from t = 0 on the peer's initial state)
E_HORIZON = 9
E_RECEIVER_TIME = 10  # 1.0: derivative_time = "receiver"
E_RATE_SPAN = 11  # the dt_s/dt estimator's window span (s)
E_COORDINATION = 12  # SafetyParams.coordination_error (rad)
E_AUTO = 13  # 1.0: recovery = "auto"
E_BACKOFF = 14
E_BACKOFF_FACTOR = 15
E_MAX_AUTO = 16
E_MAX_SAMPLES = 17  # StreamDerivative.max_samples
E_WALL = 18  # 1.0: the plant is the chain against the wall (wall_step), else the free chain (plant_step)
E_MODE_COL = 19  # column of the mode in the PEER's trace row
E_HEAD = 20  # then velocity_limit, q_min, q_max, history q, history dq, tau_prev (the hold at q0), q0, dq0 (n each)

V_MODE = 0  # the station's state (per side, in the engine)
V_ALPHA = 1
V_FRESH = 2  # _fresh_since (NaN: None)
V_TPREV = 3  # _t_prev (NaN: None)
V_RAMP = 4
V_HISTORY = 5
V_BLOCKING = 6  # a hold-reason code, 0: nothing blocks
V_LATCHED = 7
V_TRIPPED_AT = 8
V_AUTO_REARMS = 9
V_CAUSE = 10  # _latched_cause
V_OVER_SPEED = 11
V_REFUSING = 12
V_PEER_MODE = 13  # -1: none yet
V_PEER_HOLD = 14
V_PEER_DELAY = 15
V_TOP = 16  # newest accepted seq (-1: none yet)
V_NEWEST_TS = 17  # its t_sample
V_NEWEST_T = 18  # its receive time
V_NEWEST_SRC = 19  # the sender's tick of it
# the counters, PeerCoupling's of the names in ENGINE_STATS, in that order
V_FAULTS, V_HOLDS, V_VELOCITY_TRIPS, V_STALLS, V_IMPLAUSIBLE, V_RECEIVED, V_SUSPICIOUS = range(20, 27)
V_D_START, V_D_COUNT, V_D_FILTERED = 27, 28, 29  # the peer-velocity estimator's ring
V_R_START, V_R_COUNT, V_R_FILTERED = 30, 31, 32  # the dt_s/dt estimator's ring
V_REASONS = 33  # hold_reasons by code (10 slots)
V_HEAD = 43  # then peer_q (n), peer_dq (n), the velocity estimate (n), the rate estimate (1)
ENGINE_STATS = ("faults", "holds", "velocity_trips", "stalls", "implausible", "received", "suspicious")
"""The counters :func:`run_scenario` leaves in its state rows, from ``V_FAULTS`` on."""


@_jit
def _enter_hold(st: np.ndarray, reason: int) -> None:
    """PeerCoupling._enter_hold."""
    mode = st[V_MODE]
    if mode == RAMPING or mode == COUPLED:
        st[V_HOLDS] += 1.0
        st[V_REASONS + reason] += 1.0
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
    """PeerCoupling._blocking with the peer alive: the hold-reason code of what blocks, 0 for none."""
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
    """PeerCoupling.update (one session, the peer alive): the law's blend weight."""
    t_prev = st[V_TPREV]
    st[V_TPREV] = t
    if t_prev == t_prev and t - t_prev > cp[E_LINK_TIMEOUT]:
        st[V_STALLS] += 1.0
        _enter_hold(st, R_STALL)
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
def _derivative(ts: np.ndarray, qs: np.ndarray, st: np.ndarray, v_start: int, value: np.ndarray,
                span: float, tau: float, max_samples: int, t_sample: float, q: np.ndarray) -> None:  # fmt: skip
    """link.StreamDerivative.update on a ring (``ts``, ``qs``; start, count, filtered at
    ``st[v_start:v_start + 3]``): the estimate into ``value`` (one per column of ``qs``)."""
    cap = ts.shape[0]
    n = qs.shape[1]
    start = int(st[v_start])
    count = int(st[v_start + 1])
    if count > 0:
        last = ts[(start + count - 1) % cap]
        if t_sample <= last:
            if t_sample == last:
                count -= 1
            else:  # reset
                start = 0
                count = 0
                st[v_start + 2] = 0.0
    j = (start + count) % cap
    ts[j] = t_sample
    for i in range(n):
        qs[j, i] = q[i]
    count += 1
    if count == 1:
        for i in range(n):
            value[i] = 0.0
        st[v_start] = start
        st[v_start + 1] = count
        return
    lo = t_sample - span
    while count > 2 and (ts[start] < lo or count > max_samples):
        start = (start + 1) % cap
        count -= 1
    st[v_start] = start
    st[v_start + 1] = count
    filtered = st[v_start + 2] != 0.0
    a = 0.0
    if tau > 0.0 and filtered:
        a = 1.0 - math.exp((ts[(start + count - 2) % cap] - t_sample) / tau)
    if count == 2:
        inv = 1.0 / (t_sample - ts[start])
        for i in range(n):
            raw = (q[i] - qs[start, i]) * inv
            value[i] = value[i] + a * (raw - value[i]) if tau > 0.0 and filtered else raw
    else:  # link._slope: least squares over the window, sums left to right
        su = suu = 0.0
        for m in range(count):
            u = ts[(start + m) % cap] - t_sample
            su += u
            suu += u * u
        mu = su / count
        inv = 1.0 / (suu - su * mu)
        for i in range(n):
            sa = sua = 0.0
            for m in range(count):
                r = (start + m) % cap
                u = ts[r] - t_sample
                sa += qs[r, i]
                sua += u * qs[r, i]
            raw = (sua - mu * sa) * inv
            value[i] = value[i] + a * (raw - value[i]) if tau > 0.0 and filtered else raw
    if tau > 0.0:
        st[v_start + 2] = 1.0


@_jit
def _receive(st: np.ndarray, cp: np.ndarray, n: int, t: float, dt: float, src: int, pop: int,
             peer_rows: np.ndarray, peer_hold: np.ndarray, dts: np.ndarray, dqs: np.ndarray, rts: np.ndarray,
             rvs: np.ndarray, one: np.ndarray) -> None:  # fmt: skip
    """PeerCoupling.receive of one state: the peer's tick ``src``, released at its tick ``pop``."""
    seq = src + 1.0
    t_sample = src * dt
    t_pop = pop * dt
    t_release = t_sample if t_sample > t_pop else t_pop  # max(t, t_sample)
    mq = peer_rows[src, 1 : 1 + n]
    mode = st[V_MODE]
    if mode != RAMPING and mode != COUPLED:  # _plausible
        if st[V_REFUSING] != 0.0:
            st[V_REFUSING] = 0.0
            st[V_D_START : V_R_FILTERED + 1] = 0.0
    elif st[V_TOP] >= 0.0 and seq > st[V_TOP]:
        if st[V_REFUSING] == 0.0:
            a = t_sample - st[V_NEWEST_TS]
            b = t - st[V_NEWEST_T] + 0.1  # PLAUSIBLE_SLACK_S
            d = b if b < a else a
            d = d if d > 0.0 else 0.0
            ok = True
            nsrc = int(st[V_NEWEST_SRC])
            for i in range(n):  # PLAUSIBLE_SPEED_FACTOR, PLAUSIBLE_MARGIN_RAD
                if not abs(mq[i] - peer_rows[nsrc, 1 + i]) <= 2.0 * cp[E_HEAD + i] * d + 0.05:
                    ok = False
            if not ok:
                st[V_REFUSING] = 1.0
                st[V_IMPLAUSIBLE] += 1.0
                return
        else:
            st[V_IMPLAUSIBLE] += 1.0
            return
    st[V_RECEIVED] += 1.0  # LinkReceiver.offer: the newest by seq, one session
    if st[V_TOP] < 0.0:  # the first: a session, no velocity history
        st[V_D_START : V_R_FILTERED + 1] = 0.0
    elif seq > st[V_TOP]:
        jump = seq - st[V_TOP]
        if jump > 256.0 and jump > 256.0 + 10000.0 * (t - st[V_NEWEST_T]):  # MAX_SEQ_JUMP, MAX_SEQ_RATE_HZ
            st[V_SUSPICIOUS] += 1.0
            return
    else:
        return  # a duplicate or a reordered one: never used
    st[V_TOP] = seq
    st[V_NEWEST_TS] = t_sample
    st[V_NEWEST_T] = t
    st[V_NEWEST_SRC] = src
    h = V_HEAD
    if cp[E_PEER_DQ_SENT] != 0.0:
        for i in range(n):
            st[h + n + i] = peer_rows[src, 1 + n + i]
    else:
        est = st[h + 2 * n : h + 3 * n]
        _derivative(dts, dqs, st, V_D_START, est, cp[E_DERIV_SPAN], cp[E_DERIV_TAU], int(cp[E_MAX_SAMPLES]),
                    t_sample, mq)  # fmt: skip
        f = 1.0
        if cp[E_RECEIVER_TIME] != 0.0:
            one[0] = t_sample
            rate = st[h + 3 * n : h + 3 * n + 1]
            _derivative(rts, rvs, st, V_R_START, rate, cp[E_RATE_SPAN], 0.0, int(cp[E_MAX_SAMPLES]), t, one)
            f = rate[0] if rate[0] > 0.0 else 1.0
        for i in range(n):
            st[h + n + i] = est[i] * f if cp[E_RECEIVER_TIME] != 0.0 else est[i]
    for i in range(n):
        st[h + i] = mq[i]
    st[V_PEER_DELAY] = t_release - t_sample
    st[V_PEER_MODE] = peer_rows[src, int(cp[E_MODE_COL])]
    st[V_PEER_HOLD] = peer_hold[src]


@_jit
def _sinusoids(d: np.ndarray, i0: int, t: float) -> float:
    """signals.Sinusoids at t: ``d[i0]`` the offset, ``d[i0 + 1]`` the number of terms, then (a, omega, phase)."""
    value = d[i0]
    for k in range(int(d[i0 + 1])):
        j = i0 + 2 + 3 * k
        value += d[j] * math.sin(d[j + 1] * t + d[j + 2])
    return value


D_W, D_W0, D_PULSES, D_ON_LOCAL, D_ON_REMOTE, D_HEAD = 0, 1, 2, 3, 4, 5
"""Disturbance array (``engine_disturbance``): where w, w0 and the pulses start, whether w acts on
each side; the pulses block is [count, then (side, start, stop, torque (n)) each]."""
O_K, O_B, O_K_H, O_REPEAT, O_POINTS, O_HEAD = 0, 1, 2, 3, 4, 5
"""Operator array (``engine_operator``): K, B, k_h, repeat_period, the number of set-points, then
alpha (n), torque_limit (n) and each set-point (t, q (n))."""


PLANT_MODEL, PLANT_WALL, PLANT_EXTERNAL = 0.0, 1.0, 2.0
"""``couplings[side, E_WALL]``: the side's plant is the free chain (:func:`_plant_step`), the chain
against the wall (:func:`_wall_step`), or stepped outside the kernel (the pymunk world, between
:func:`hybrid_tick` calls)."""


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
    one, q, dq, extra = ws[:1], ws[1 : 1 + n], ws[1 + n : 1 + 2 * n], ws[1 + 2 * n : 1 + 3 * n]
    w, net, target = ws[1 + 3 * n : 1 + 4 * n], ws[1 + 4 * n : 1 + 5 * n], ws[1 + 5 * n : 1 + 6 * n]
    scratch = ws[1 + 6 * n :]
    while cur < arr.shape[0] and arr[cur, 1] < k:  # what the peer released at tick k - 1
        _receive(st, cp, n, t, dt, arr[cur, 0], arr[cur, 1], peer_rows, peer_hold, dts, dqs, rts, rvs, one)
        cur += 1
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
    for i in range(n):
        extra[i] = 0.0
        target[i] = math.nan
    if side == 0:  # the operator (operator_torque: the script, then spring_torque)
        points = int(op[O_POINTS])
        p0 = O_HEAD + 2 * n
        if points > 0 and not t < op[p0]:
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
    return cur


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
                 hold_hist: np.ndarray, cout: np.ndarray, c: np.ndarray, ws: np.ndarray) -> None:  # fmt: skip
    """The end of Station.step: the trace row ``rows[k]`` (the remote's contact from ``c``) and the
    hold code sent at tick k into ``hold_hist[k]``."""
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
    hold_hist[k] = st[V_BLOCKING] if st[V_MODE] == HOLDING else 0.0  # PeerCoupling.hold_code


@_jit
def _ws_width(n: int) -> int:
    """A side's work row: ``[one, q, dq, extra, w, net, target]`` (1 + 6 n), then the stages' scratch."""
    return 1 + 6 * n + max(_wall_ws(n), _coupled_ws(n), n * n + (FD_WS_EXTRA + 1) * n)


@_jit
def _start_side(n: int, cp: np.ndarray, st: np.ndarray, xp: np.ndarray, xc: np.ndarray) -> None:
    """A side's state before its first tick (waiting, or coupled on Theorem 2's initial history), its
    plant at (q0, dq0) in ``xp`` and the last applied torque (the hold at q0) in ``xc``."""
    v0 = E_HEAD
    for i in range(st.shape[0]):
        st[i] = 0.0
    st[V_FRESH] = st[V_TPREV] = st[V_PEER_DELAY] = math.nan
    st[V_PEER_MODE] = st[V_TOP] = -1.0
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
