"""The control laws (Law 1, Law 2, PD+d, the safe hold) on the ``gains`` array (offsets ``G_*``) and
the torque path of a station (:func:`coupled`: the law blended with the hold, soft joint limits, the
rate limit, saturation; ``safety`` offsets ``S_*``)."""

from __future__ import annotations

import math

import numpy as np
from teleop.shared.model.kernel._build import _jit, _jit_entry
from teleop.shared.model.kernel.dynamics import (
    FD_WS_EXTRA,
    LAW1,
    LAW2,
    P_N,
    PDD,
    _gravity_torque,
    _model_term,
    _plant_step,
)

G_KIND = 0
G_N = 1
G_GRAVITY = 2
G_LAM = 3  # lambda (1/s)
G_KT = 4  # k_t (N m s/rad)
G_KS = 5  # k_s
G_KD = 6  # k_d (Law 2)
G_SIGMA = 7  # sigma, exponent of phi = psi(e)^sigma (Law 1)
G_S_EXP = 8  # exponent of psi(s): rho (Law 1) or beta (Law 2)
G_GAMMA = 9  # robust parameter gain (eq. 18)
G_THRESHOLD = 10  # its boundary layer beta_i
G_D = 11  # robust disturbance gain (eq. 19, Law 1)
G_EPS = 12  # its boundary layer
G_E0 = 13  # linear region of phi (rad, Law 1)
G_S0 = 14  # boundary layer of psi(s) (rad/s)
G_KP = 15  # PD+d stiffness (N m/rad)
G_B = 16  # PD+d damping (N m s/rad)
G_DAMPING = 17  # hold damping (N m s/rad)
G_HAS_LIMIT = 18  # 1.0: clip tau to the limits that follow
G_HEAD = 19  # then torque limits (n), then Theta0 (p)
_GAIN_NAMES = ("lam", "k_t", "k_s", "k_d", "sigma", "s_exp", "gamma", "threshold", "d", "eps", "e0", "s0", "k_p", "b",
               "damping")  # fmt: skip
"""pack_gains's names of the slots G_LAM ... G_DAMPING, in that order."""


# -- scalar helpers (laws.py, one component) -----------------------------------------------


@_jit
def _signed_power(x: float, a: float) -> float:
    if x > 0.0:
        return x**a
    if x < 0.0:
        return -((-x) ** a)
    return 0.0


@_jit
def _smooth_signed_power(x: float, a: float, x0: float) -> float:
    """laws.smooth_signed_power."""
    if x0 <= 0.0:
        return _signed_power(x, a)
    return x * (x * x + x0 * x0) ** (0.5 * (a - 1.0))


@_jit
def _regularised_power(x: float, dx: float, a: float, x0: float) -> tuple[float, float]:
    """laws.regularised_power: (phi, dphi)."""
    ax = abs(x)
    if ax < x0:
        slope = x0 ** (a - 1.0)
        return slope * x, slope * dx
    return math.copysign(ax**a, x), a * ax ** (a - 1.0) * dx


# -- the laws ------------------------------------------------------------------------------


@_jit
def _law_torque(gains: np.ndarray, x: np.ndarray, out: np.ndarray, ws: np.ndarray) -> None:
    """The law's torque (N m) into ``out[:n]``, s (rad/s) into ``out[n:2n]``, saturated (0/1) into
    ``out[2n]``: Law 1, Law 2, PD+d (s = q') or the hold (s = 0), by ``gains[G_KIND]``."""
    kind = int(gains[G_KIND])
    n = int(gains[G_N])
    gravity = gains[G_GRAVITY]
    t0 = G_HEAD + n
    q = x[:n]
    dq = x[n : 2 * n]
    e = x[2 * n : 3 * n]
    de = x[3 * n : 4 * n]
    w0 = x[4 * n : 5 * n]
    tau = ws[:n]
    s = out[n : 2 * n]
    if kind == LAW1 or kind == LAW2:
        lam = gains[G_LAM]
        xi = ws[n : 2 * n]
        dxi = ws[2 * n : 3 * n]
        if kind == LAW1:
            for i in range(n):
                phi, dphi = _regularised_power(e[i], de[i], gains[G_SIGMA], gains[G_E0])
                xi[i] = lam * phi
                dxi[i] = lam * dphi
        else:
            for i in range(n):
                xi[i] = lam * e[i]
                dxi[i] = lam * de[i]
        _model_term(gains, t0, gains[G_GAMMA], gains[G_THRESHOLD], gravity, n, q, dq, xi, dxi, s, tau, ws[3 * n :])
        k_t = gains[G_KT]
        k_s = gains[G_KS]
        a = gains[G_S_EXP]
        s0 = gains[G_S0]
        if kind == LAW1:
            norm2 = 0.0
            for i in range(n):
                norm2 += s[i] * s[i]
            norm = math.sqrt(norm2)
            dw = gains[G_D] / norm if norm > gains[G_EPS] else gains[G_D] / gains[G_EPS]
            for i in range(n):
                tau[i] = tau[i] - k_t * s[i] - k_s * _smooth_signed_power(s[i], a, s0) - w0[i] - dw * s[i]
        else:
            k_d = gains[G_KD]
            for i in range(n):
                tau[i] = tau[i] - k_t * s[i] + k_d * de[i] - k_s * _smooth_signed_power(s[i], a, s0)
    else:
        _gravity_torque(gains, t0, gravity, n, q, tau)
        if kind == PDD:
            k_p = gains[G_KP]
            b = gains[G_B]
            for i in range(n):
                tau[i] = k_p * e[i] - b * dq[i] + tau[i]
                s[i] = dq[i]
        else:
            damping = gains[G_DAMPING]
            for i in range(n):
                tau[i] = tau[i] - damping * dq[i]
                s[i] = 0.0
    saturated = 0.0
    if gains[G_HAS_LIMIT] != 0.0:
        for i in range(n):
            lim = gains[G_HEAD + i]
            v = _clamp(tau[i], lim)
            if v != tau[i] and v == v:
                saturated = 1.0
            out[i] = v
    else:
        for i in range(n):
            out[i] = tau[i]
    out[2 * n] = saturated


@_jit
def _law_ws(n: int) -> int:
    return 9 * n + 3 * (n * (n + 3) // 2)


@_jit_entry("void(f8[:], f8[:], f8[:])")
def law_torque(gains: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    """:func:`_law_torque` with its own scratch."""
    _law_torque(gains, x, out, np.empty(_law_ws(int(gains[G_N]))))


@_jit_entry("void(f8[:], f8[:], f8[:], f8, f8[:])")
def tick(plant: np.ndarray, gains: np.ndarray, x: np.ndarray, dt: float, out: np.ndarray) -> None:
    """The law (into ``out``), then one plant step of dt (s) under its torque plus ``tau_extra``."""
    n = int(plant[P_N])
    ws = np.empty(n + max(_law_ws(n), n * n + (FD_WS_EXTRA + 1) * n))  # one allocation: the scratch of every stage
    _law_torque(gains, x, out, ws[n:])
    tau = ws[:n]
    for i in range(n):
        tau[i] = out[i] + x[5 * n + i]
    _plant_step(plant, x, tau, dt, ws[n:])


S_MARGIN = 0  # safety (pack_safety): soft-zone width inside each hard limit (rad)
S_K_SOFT = 1  # the soft zone's stiffness (N m/rad)
S_D_SOFT = 2  # its damping on outward speed (N m s/rad)
S_MAX_STEP = 3  # largest change of the applied torque per tick (N m)
S_HEAD = 4  # then q_min (n), q_max (n), the side's torque limit (n)


@_jit
def _clamp(v: float, lim: float) -> float:
    """v limited to [-lim, lim] (the value of max(-lim, min(lim, v))); a NaN stays NaN, so the
    finiteness checks after a clamp still see it (a NaN compared false would become +lim)."""
    if v != v:
        return v
    v = v if v < lim else lim
    return v if v > -lim else -lim


@_jit
def _finite(v: np.ndarray, a: int, b: int) -> bool:
    for i in range(a, b):
        if not math.isfinite(v[i]):
            return False
    return True


@_jit
def _coupled_ws(n: int) -> int:
    return 8 * n + 1 + _law_ws(n)


@_jit_entry("void(f8[:], f8[:], f8[:], f8[:], f8, f8[:])")
def coupled(
    gains: np.ndarray, hold: np.ndarray, safety: np.ndarray, x: np.ndarray, alpha: float, out: np.ndarray
) -> None:
    """A station's applied torque of one tick: :func:`_coupled` with its own scratch."""
    _coupled(gains, hold, safety, x, alpha, out, np.empty(_coupled_ws(int(gains[G_N]))))


@_jit
def _coupled(
    gains: np.ndarray, hold: np.ndarray, safety: np.ndarray, x: np.ndarray, alpha: float, out: np.ndarray,
    ws: np.ndarray,
) -> None:  # fmt: skip
    """A station's applied torque of one tick (the torque part of ``Station._forces``).

    ``x`` (6 n): ``[q, dq, peer_q, peer_dq, w0, tau_prev]``, ``tau_prev`` replaced by this tick's
    torque; ``out`` (3 n + 3): ``[tau (n), s (n), e (n), saturated, alpha, fault]``. The law blended
    by ``alpha`` with the hold and saturated; a non-finite law input or output is a fault and uses
    the hold (alpha 0, e 0, s = q'); a non-finite hold gives zero torque (a fault when alpha <= 0).
    Then the soft joint limits, the rate limit from ``tau_prev`` and the side's limit again.
    """
    n = int(gains[G_N])
    lim0 = S_HEAD + 2 * n
    xl = ws[: 6 * n]  # the law's x: [q, dq, e, de, w0, 0]
    lo = ws[6 * n : 8 * n + 1]  # the law's out
    scratch = ws[8 * n + 1 :]
    tau = out[:n]
    s = out[n : 2 * n]
    e = out[2 * n : 3 * n]
    fault = 0.0
    done = False
    for i in range(n):
        xl[i] = x[i]
        xl[n + i] = x[n + i]
        xl[4 * n + i] = x[4 * n + i]
        xl[5 * n + i] = 0.0
        e[i] = 0.0
    if alpha > 0.0:
        for i in range(n):
            xl[2 * n + i] = x[2 * n + i] - x[i]
            xl[3 * n + i] = x[3 * n + i] - x[n + i]
        if _finite(xl, 2 * n, 5 * n):
            _law_torque(gains, xl, lo, scratch)
            if alpha >= 1.0:
                for i in range(n):
                    tau[i] = lo[i]
            else:
                _law_torque(hold, xl, out, scratch)  # the hold's torque into out[:n] (its s is overwritten below)
                beta = 1.0 - alpha
                for i in range(n):
                    tau[i] = alpha * lo[i] + beta * tau[i]
            ok = True
            for i in range(n):
                if not math.isfinite(tau[i]):  # before the clamp, which would make a NaN the limit
                    ok = False
                tau[i] = _clamp(tau[i], safety[lim0 + i])
            if ok:
                for i in range(n):
                    s[i] = lo[n + i]
                    e[i] = xl[2 * n + i]
                out[3 * n] = lo[2 * n]
                out[3 * n + 1] = alpha
                done = True
        if not done:
            fault = 1.0
    if not done:
        _law_torque(hold, xl, out, scratch)  # tau = the hold (its limit-free torque), s = 0
        if not _finite(out, 0, n):
            if alpha <= 0.0:
                fault = 1.0
            for i in range(n):
                tau[i] = 0.0
        for i in range(n):
            tau[i] = _clamp(tau[i], safety[lim0 + i])  # finite here: as max(-lim, min(lim, tau))
            s[i] = x[n + i]
        out[3 * n] = 0.0
        out[3 * n + 1] = 0.0
    out[3 * n + 2] = fault
    # the soft zone inside the hard limits, then the rate limit and the side's limit
    margin = safety[S_MARGIN]
    for i in range(n):
        q = x[i]
        low = safety[S_HEAD + i] + margin
        high = safety[S_HEAD + n + i] - margin
        if q < low:
            dq = x[n + i]
            tau[i] += safety[S_K_SOFT] * (low - q) - safety[S_D_SOFT] * (dq if dq < 0.0 else 0.0)
        elif q > high:
            dq = x[n + i]
            tau[i] += -safety[S_K_SOFT] * (q - high) - safety[S_D_SOFT] * (dq if dq > 0.0 else 0.0)
    max_step = safety[S_MAX_STEP]
    within = True
    for i in range(n):
        d = tau[i] - x[5 * n + i]
        if not (-max_step <= d <= max_step):
            within = False
    if not within:
        for i in range(n):
            d = tau[i] - x[5 * n + i]
            d = d if d < max_step else max_step
            d = d if d > -max_step else -max_step
            tau[i] = x[5 * n + i] + d
    for i in range(n):
        lim = safety[lim0 + i]
        v = tau[i] if tau[i] < lim else lim
        v = v if v > -lim else -lim
        tau[i] = v
        x[5 * n + i] = v
