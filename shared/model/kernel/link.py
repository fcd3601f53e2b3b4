"""The peer's stream, compiled: the link's bookkeeping (LinkReceiver: newest by sequence number, loss,
duplicates, reordering, sessions), the plausibility check and the velocity estimate
(StreamDerivative), on the station's state ``st`` (offsets ``V_*``)."""

from __future__ import annotations

import math

import numpy as np
from teleop.shared.model.kernel._build import _jit
from teleop.shared.model.kernel.layout import (
    COUPLED,
    E_DERIV_SPAN,
    E_DERIV_TAU,
    E_HEAD,
    E_MAX_SAMPLES,
    E_MODE_COL,
    E_PEER_DQ_SENT,
    E_RATE_SPAN,
    E_RECEIVER_TIME,
    MAX_SEQ_JUMP,
    MAX_SEQ_RATE_HZ,
    RAMPING,
    SEQ_WINDOW,
    V_BASE,
    V_D_START,
    V_DUPLICATES,
    V_HEAD,
    V_IMPLAUSIBLE,
    V_LOST,
    V_LOST_CLOSED,
    V_MODE,
    V_NEW_SESSIONS,
    V_NEWEST_T,
    V_NEWEST_TS,
    V_PEER_DELAY,
    V_PEER_HOLD,
    V_PEER_MODE,
    V_R_FILTERED,
    V_R_START,
    V_RECEIVED,
    V_REFUSING,
    V_REORDERED,
    V_SESSION,
    V_SESSIONS,
    V_STALE_EPOCH,
    V_SUSPICIOUS,
    V_TOO_OLD,
    V_TOP,
    V_WINDOW,
    WINDOW_WORDS,
)
from teleop.shared.model.kernel.passivity import PS_ON, PS_PEER_COL, _energy_received, _reset_peer_energy, passivity_at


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
def _window_has(st: np.ndarray, seq: float) -> bool:
    """Whether ``seq`` is marked in the ring of the last SEQ_WINDOW sequence numbers."""
    i = int(seq) % SEQ_WINDOW
    return (int(st[V_WINDOW + i // 32]) >> (i % 32)) & 1 == 1


@_jit
def _window_mark(st: np.ndarray, seq: float) -> None:
    i = int(seq) % SEQ_WINDOW
    st[V_WINDOW + i // 32] = float(int(st[V_WINDOW + i // 32]) | (1 << (i % 32)))


@_jit
def _window_advance(st: np.ndarray, top: float, seq: float) -> None:
    """The ring moved from ``top`` to ``seq`` (> top): the numbers between are unmarked, ``seq`` marked."""
    if seq - top >= SEQ_WINDOW:
        for w in range(WINDOW_WORDS):
            st[V_WINDOW + w] = 0.0
    else:
        for s in range(int(top) + 1, int(seq) + 1):
            i = s % SEQ_WINDOW
            st[V_WINDOW + i // 32] = float(int(st[V_WINDOW + i // 32]) & ~(1 << (i % 32)))
    _window_mark(st, seq)


@_jit
def _offer(st: np.ndarray, t: float, session: float, seq: float) -> bool:
    """LinkReceiver.offer of a plausible state of the peer's ``session`` (1, 2, ...: its epochs as the
    caller numbers them, a higher one for an epoch never seen): True when it is the newest to use."""
    st[V_RECEIVED] += 1.0
    if session == st[V_SESSION]:
        top = st[V_TOP]
        if seq > top:
            jump = seq - top
            if jump > MAX_SEQ_JUMP and jump > MAX_SEQ_JUMP + MAX_SEQ_RATE_HZ * (t - st[V_NEWEST_T]):
                st[V_SUSPICIOUS] += 1.0
                return False
            st[V_LOST] += jump - 1.0
            _window_advance(st, top, seq)
            return True
        if top - seq >= SEQ_WINDOW:
            st[V_REORDERED] += 1.0
            st[V_TOO_OLD] += 1.0
            return False
        if _window_has(st, seq):
            st[V_DUPLICATES] += 1.0
            return False
        _window_mark(st, seq)
        st[V_REORDERED] += 1.0
        if seq >= st[V_BASE]:
            st[V_LOST] -= 1.0
        else:
            st[V_LOST] += st[V_BASE] - seq - 1.0
            st[V_BASE] = seq
        return False
    if session < st[V_SESSION]:  # an epoch the peer left
        st[V_STALE_EPOCH] += 1.0
        return False
    if st[V_SESSION] > 0.0:
        st[V_NEW_SESSIONS] += 1.0
    st[V_SESSIONS] += 1.0
    st[V_SESSION] = session
    st[V_LOST_CLOSED] += st[V_LOST]
    st[V_LOST] = 0.0
    st[V_BASE] = seq
    for w in range(WINDOW_WORDS):
        st[V_WINDOW + w] = 0.0
    _window_mark(st, seq)
    st[V_D_START : V_R_FILTERED + 1] = 0.0  # a new session: no velocity estimate across it
    return True


@_jit
def _receive_msg(st: np.ndarray, cp: np.ndarray, n: int, t: float, session: float, seq: float, t_sample: float,
                 t_release: float, mq: np.ndarray, mdq: np.ndarray, mode: float, hold: float, dts: np.ndarray,
                 dqs: np.ndarray, rts: np.ndarray, rvs: np.ndarray, one: np.ndarray, energy: np.ndarray) -> bool:  # fmt: skip
    """PeerCoupling.receive of one state received at t (s): ``mq``, ``mdq`` its joints (n, rad and
    rad/s), ``mode`` and ``hold`` its coupling mode and hold code, ``energy`` its passivity layer's
    energy in (n, J; read only with the layer on). True when the link took it as the newest (only such
    a sample may be timed)."""
    h = V_HEAD
    if st[V_MODE] != RAMPING and st[V_MODE] != COUPLED:  # _plausible
        if st[V_REFUSING] != 0.0:
            st[V_REFUSING] = 0.0
            st[V_D_START : V_R_FILTERED + 1] = 0.0
    elif st[V_TOP] >= 0.0 and session == st[V_SESSION] and seq > st[V_TOP]:
        if st[V_REFUSING] == 0.0:
            a = t_sample - st[V_NEWEST_TS]
            b = t - st[V_NEWEST_T] + 0.1  # PLAUSIBLE_SLACK_S
            d = b if b < a else a
            d = d if d > 0.0 else 0.0
            ok = True
            for i in range(n):  # PLAUSIBLE_SPEED_FACTOR, PLAUSIBLE_MARGIN_RAD; peer_q is the newest's q
                if not abs(mq[i] - st[h + i]) <= 2.0 * cp[E_HEAD + i] * d + 0.05:
                    ok = False
            if not ok:
                st[V_REFUSING] = 1.0
                st[V_IMPLAUSIBLE] += 1.0
                return False
        else:
            st[V_IMPLAUSIBLE] += 1.0
            return False
    layer = cp[passivity_at(n) + PS_ON] != 0.0
    if layer and session > st[V_SESSION] and st[V_SESSION] > 0.0:
        _reset_peer_energy(st, n)  # a new epoch of the peer: its energies (and what it was sent) start at 0
    if not _offer(st, t, session, seq):
        return False
    if layer:
        _energy_received(st, n, energy)
    st[V_TOP] = seq
    st[V_NEWEST_TS] = t_sample
    st[V_NEWEST_T] = t
    if cp[E_PEER_DQ_SENT] != 0.0:
        for i in range(n):
            st[h + n + i] = mdq[i]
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
    st[V_PEER_MODE] = mode
    st[V_PEER_HOLD] = hold
    return True


@_jit
def _receive(st: np.ndarray, cp: np.ndarray, n: int, t: float, dt: float, src: int, pop: int,
             peer_rows: np.ndarray, peer_hold: np.ndarray, dts: np.ndarray, dqs: np.ndarray, rts: np.ndarray,
             rvs: np.ndarray, one: np.ndarray) -> None:  # fmt: skip
    """The simulator's receive: the peer's state of its tick ``src`` (its trace row), released at its
    tick ``pop``, in the peer's one session."""
    t_sample = src * dt
    t_pop = pop * dt
    t_release = t_sample if t_sample > t_pop else t_pop  # max(t, t_sample)
    col = int(cp[passivity_at(n) + PS_PEER_COL])  # the peer's E_in in its row: what its packet carries
    _receive_msg(st, cp, n, t, 1.0, src + 1.0, t_sample, t_release, peer_rows[src, 1 : 1 + n],
                 peer_rows[src, 1 + n : 1 + 2 * n], peer_rows[src, int(cp[E_MODE_COL])], peer_hold[src], dts, dqs,
                 rts, rvs, one, peer_rows[src, col : col + n])  # fmt: skip
