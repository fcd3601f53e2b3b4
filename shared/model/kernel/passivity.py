"""The time-domain passivity layer (TDPA, issue 27; docs/PASSIVITY.md), compiled: per side, the energy
the coupling exchanges with the arm, an observer of the energy it created and a damping controller that
dissipates it, around whatever law the side runs.

Per channel (one per joint, or one for the whole arm), each tick of dt:

* the coupling torque ``tau_c = a (law(q, dq, e, de) - law(q, dq, 0, 0)) + tau_dc``: the part of the
  law's torque the peer's state makes (``a`` the coupling's blend weight; the law's own damping,
  gravity and disturbance terms at e = 0 are the side's, not the coupling's), plus the drift
  compensation's spring ``tau_dc`` (below);
* its power into the coupling ``p = -tau_c . dq`` booked as energy in (``p > 0``) or out (``p < 0``):
  ``E_in += max(p, 0) dt``, ``E_out += max(-p, 0) dt``;
* the observer ``W = E_in(peer, the largest received) - E_out + E_diss``;
* when ``W < 0``, the damping ``alpha = min(-W / (dt max(|dq|^2, v_floor^2)), alpha_max)``, the
  torque ``-alpha dq`` (after the station's rate limit, within its torque limit), its dissipation
  booked as ``E_diss += alpha |dq|^2 dt`` (of the torque the limit let through);
* drift compensation (``drift`` > 0): while the observer has a surplus (``W > 0`` before the tick),
  the spring ``tau_dc = drift e`` is added; it is part of ``tau_c``, so what it costs is observed.

The parameters are the block ``cp[passivity_at(n) + PS_*]``, the state the block
``st[passivity_state(n) + k n + i]`` (``k``: ``PV_*``, i the channel). With ``PS_ON`` 0 nothing here runs.
"""

from __future__ import annotations

import numpy as np
from teleop.shared.model.kernel._build import _jit
from teleop.shared.model.kernel.laws import G_N, S_HEAD, _coupled_ws, _law_torque, _law_ws
from teleop.shared.model.kernel.layout import E_HEAD, V_HEAD

PS_ON, PS_ALPHA_MAX, PS_FLOOR, PS_PER_JOINT, PS_DRIFT, PS_DT, PS_PEER_COL, PS_WIDTH = range(8)
"""The layer's parameters, after the coupling row's other blocks: on (1.0), alpha_max (N m s/rad),
the velocity floor (rad/s), per joint (1.0) or per arm, the drift compensation's stiffness (N m/rad,
0: off), the tick dt (s), the column of E_in in the peer's trace row (the simulator's packets)."""
PV_E_IN, PV_E_OUT, PV_E_DISS, PV_E_PEER, PV_W, PV_ALPHA, PV_LIMITED, PV_WIDTH = range(8)
"""The layer's state, n wide each (channel i; per arm: channel 0): energy in, out, dissipated (J), the
largest peer's energy in received (J), the observer W (J), the damping (N m s/rad), 1.0 when alpha_max or
the floor limited the controller this tick."""


@_jit
def passivity_at(n: int) -> int:
    """Where the layer's parameters start in the coupling row ``cp``."""
    return E_HEAD + 8 * n


@_jit
def passivity_state(n: int) -> int:
    """Where the layer's state starts in the station's state ``st``."""
    return V_HEAD + 3 * n + 1


@_jit
def state_width(n: int) -> int:
    """The length of a station's state ``st`` for n joints."""
    return V_HEAD + 3 * n + 1 + PV_WIDTH * n


@_jit
def passivity_ws(n: int) -> int:
    """The scratch the layer needs after :func:`_coupled`'s (the law's output at e = 0, its scratch)."""
    return _coupled_ws(n) + 2 * n + 1 + _law_ws(n)


@_jit
def _energy_received(st: np.ndarray, n: int, energy: np.ndarray) -> None:
    """A peer's state taken as the newest: its energy in, kept as the largest received per channel
    (loss and reordering cannot make it go backwards; NaN and negative values are ignored)."""
    v0 = passivity_state(n) + PV_E_PEER * n
    for i in range(n):
        v = energy[i]
        if v > st[v0 + i]:
            st[v0 + i] = v


@_jit
def _reset_peer_energy(st: np.ndarray, n: int) -> None:
    """A new session of the peer: its energy counters start again at 0, and so does what it was sent."""
    p0 = passivity_state(n)
    for k in range(PV_WIDTH):
        for i in range(n):
            st[p0 + k * n + i] = 0.0


@_jit
def _passivity(st: np.ndarray, cp: np.ndarray, gains: np.ndarray, safety: np.ndarray, n: int, xc: np.ndarray,
               cout: np.ndarray, scratch: np.ndarray) -> None:  # fmt: skip
    """The layer on one tick after :func:`_coupled` (``xc``, ``cout``, its ``scratch`` as it left them):
    books the coupling's energy, runs the observer and adds the damping (and the drift spring) to the
    applied torque ``cout[:n]``. See the module doc."""
    a0 = passivity_at(n)
    p0 = passivity_state(n)
    dt = cp[a0 + PS_DT]
    per_joint = cp[a0 + PS_PER_JOINT] != 0.0
    floor = cp[a0 + PS_FLOOR]
    alpha_max = cp[a0 + PS_ALPHA_MAX]
    drift = cp[a0 + PS_DRIFT]
    lim0 = S_HEAD + 2 * int(gains[G_N])
    blend = cout[3 * n + 1]  # the coupling's weight (0: the hold, no coupling torque)
    cw = _coupled_ws(n)
    xl, lo = scratch[: 6 * n], scratch[6 * n : 8 * n + 1]  # _coupled's law input and output
    tau_c = scratch[cw : cw + 2 * n + 1]
    dq = xc[n : 2 * n]
    if blend > 0.0:
        for i in range(2 * n, 4 * n):
            xl[i] = 0.0
        _law_torque(gains, xl, tau_c, scratch[cw + 2 * n + 1 :])
        for i in range(n):
            tau_c[i] = blend * (lo[i] - tau_c[i])
    else:
        for i in range(n):
            tau_c[i] = 0.0
    channels = n if per_joint else 1
    if drift > 0.0:  # while the channel has a surplus: the spring on e, within the torque limit
        for i in range(n):
            c = i if per_joint else 0
            if blend > 0.0 and st[p0 + PV_W * n + c] > 0.0:
                before = cout[i]
                v = before + blend * drift * cout[2 * n + i]
                lim = safety[lim0 + i]
                v = v if v < lim else lim
                v = v if v > -lim else -lim
                cout[i] = v
                tau_c[i] += v - before
    for c in range(channels):  # the energy of this tick, the observer
        p = 0.0
        for i in range(n):
            if per_joint and i != c:
                continue
            p -= tau_c[i] * dq[i]
        e = p * dt
        if e > 0.0:
            st[p0 + PV_E_IN * n + c] += e
        elif e < 0.0:
            st[p0 + PV_E_OUT * n + c] -= e
    for c in range(channels):  # the controller
        w = st[p0 + PV_E_PEER * n + c] - st[p0 + PV_E_OUT * n + c] + st[p0 + PV_E_DISS * n + c]
        alpha = 0.0
        limited = 0.0
        if w < 0.0:
            v2 = 0.0
            for i in range(n):
                if per_joint and i != c:
                    continue
                v2 += dq[i] * dq[i]
            f2 = floor * floor
            if v2 < f2:
                limited = 1.0
            alpha = -w / (dt * (v2 if v2 > f2 else f2))
            if alpha > alpha_max:
                alpha = alpha_max
                limited = 1.0
            dissipated = 0.0
            for i in range(n):
                if per_joint and i != c:
                    continue
                before = cout[i]
                lim = safety[lim0 + i]
                v = before - alpha * dq[i]
                v = v if v < lim else lim
                v = v if v > -lim else -lim
                cout[i] = v
                dissipated -= (v - before) * dq[i] * dt
            st[p0 + PV_E_DISS * n + c] += dissipated
            w = st[p0 + PV_E_PEER * n + c] - st[p0 + PV_E_OUT * n + c] + st[p0 + PV_E_DISS * n + c]
        st[p0 + PV_W * n + c] = w
        st[p0 + PV_ALPHA * n + c] = alpha
        st[p0 + PV_LIMITED * n + c] = limited


@_jit
def _passivity_row(st: np.ndarray, n: int, rows: np.ndarray, k: int, j: int) -> None:
    """The layer's columns of the trace row ``rows[k]`` from column j: W, alpha, E_in, E_out, E_diss (n each)."""
    p0 = passivity_state(n)
    for i in range(n):
        rows[k, j + i] = st[p0 + PV_W * n + i]
        rows[k, j + n + i] = st[p0 + PV_ALPHA * n + i]
        rows[k, j + 2 * n + i] = st[p0 + PV_E_IN * n + i]
        rows[k, j + 3 * n + i] = st[p0 + PV_E_OUT * n + i]
        rows[k, j + 4 * n + i] = st[p0 + PV_E_DISS * n + i]
