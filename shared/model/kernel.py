# Over 600 lines on purpose: numba compiles and caches per module, and the jitted functions call each
# other and share the packed layouts (G_*, P_*); splitting them would spell the layouts twice.
"""The compiled kernel: chain dynamics, the control laws and one integrator step on packed float64 arrays.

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

from __future__ import annotations

import hashlib
import importlib
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, TextIO, cast

import numpy as np
from teleop.shared.model.chain import ChainModel, n_params

__all__ = [
    "COMPILED",
    "COLD_COMPILE_S",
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
]


AOT_MODULE = "teleop.shared.model._kernel_compiled"  # the entry points' AOT build (``make kernel``), beside this file


def _source_tag() -> int:
    """What an AOT build must match (60 bits): the SHA-256 of this file, numpy's version and this CPU."""
    digest = hashlib.sha256()
    with open(__file__, "rb") as f:
        digest.update(f.read())
    digest.update(f"numpy {np.__version__}".encode())
    try:
        with open("/proc/cpuinfo", "rb") as f:
            cpu = [ln for ln in f.read().splitlines() if ln.startswith((b"model name", b"flags"))][:2]
    except OSError:
        cpu = []
    import platform

    digest.update(b"\n".join(cpu) + platform.machine().encode())
    return int(digest.hexdigest()[:15], 16)


_SOURCE_TAG = _source_tag()  # once, at import: a build made later tags the code this process compiled


def _flag(name: str) -> bool:
    return os.environ.get(name, "") not in ("", "0")


def _load_aot() -> Any:
    """The AOT module when it exists, is allowed (``TELEOP_NO_NUMBA``, ``TELEOP_NO_AOT`` unset) and
    was built from this very source; None otherwise."""
    if _flag("TELEOP_NO_NUMBA") or _flag("TELEOP_NO_AOT"):
        return None
    try:
        module = importlib.import_module(AOT_MODULE)
        return module if module.source_tag() == _SOURCE_TAG else None
    except Exception:  # noqa: BLE001 - no build, a broken one, a stranger of that name: the JIT serves
        return None


def _load_numba() -> Any:
    if _flag("TELEOP_NO_NUMBA") or _aot is not None:
        return None
    try:
        import numba
    except ImportError:
        return None
    return numba


_aot = _load_aot()
_numba = _load_numba()
COMPILED: bool = _numba is not None or _aot is not None  # False: plain Python
MODE: str = "aot" if _aot is not None else "jit" if _numba is not None else "python"  # docs/ARCHITECTURE.md

COLD_COMPILE_S = 6.0  # s: a cold compile of the entry points on the project's 2-core VM, rounded up


def _jit(func: Callable[..., Any]) -> Callable[..., Any]:
    """The inner functions: ``numba.njit(cache=True, _nrt=False)`` when numba imports, else the function.

    No reference counting (none allocates; every array is the caller's): on ``run_scenario``
    (paper-law2, 35 s) its atomic counts took 42 % of the run, 0.33 s with them, 0.19 s without.
    """
    if _numba is None:
        return func
    return _numba.njit(cache=True, _nrt=False)(func)


_AOT_EXPORTS: dict[str, tuple[str, Callable[..., Any]]] = {}  # name: (numba signature, Python source)


def _jit_entry(signature: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """The entry points called from Python (they allocate their scratch): numba's JIT, the AOT build's
    function of the same name, or the function itself. ``signature`` (numba's, e.g. ``"void(f8[:],
    f8)"``) is what the AOT build exports; it checks no argument (another dtype or dimension gives
    wrong numbers or a crash), so callers pass float64 / int64 arrays of the declared dimensions.
    """

    def decorate(func: Callable[..., Any]) -> Callable[..., Any]:
        _AOT_EXPORTS[func.__name__] = (signature, func)
        if _aot is not None:
            return cast(Callable[..., Any], getattr(_aot, func.__name__))
        if _numba is None:
            return func
        return cast(Callable[..., Any], _numba.njit(cache=True)(func))

    return decorate


# -- layouts -------------------------------------------------------------------------------

LAW1, LAW2, PDD, HOLD = 1, 2, 3, 4
"""Kinds of law in ``gains[G_KIND]``: Law 1, Law 2, PD+d, the safe hold."""

P_N, P_GRAVITY, P_THETA = 0, 1, 2  # plant: n, gravity, Theta from P_THETA, then friction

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


# -- the chain -----------------------------------------------------------------------------


@_jit
def _model_term(
    theta0: np.ndarray,
    t0: int,
    gamma: float,
    threshold: float,
    gravity: float,
    n: int,
    q: np.ndarray,
    dq: np.ndarray,
    xi: np.ndarray,
    dxi: np.ndarray,
    s: np.ndarray,
    model: np.ndarray,
    ws: np.ndarray,
) -> None:
    """s = q' - xi and Y(q, q', xi, xi') Theta_hat into ``model``, Theta_hat = Theta0 - scale Y^T s
    (eq. 18, Theta0 at ``theta0[t0:]``), in O(n^2). ``ws``: scratch of 6 n + 3 p floats."""
    p = n * (n + 3) // 2
    phi = ws[:n]
    w = ws[n : 2 * n]
    u = ws[2 * n : 3 * n]
    du = ws[3 * n : 4 * n]
    ps = ws[4 * n : 5 * n]  # S s
    r = ws[5 * n : 6 * n]
    acc_phi = acc_w = acc_u = acc_du = acc_s = 0.0
    for i in range(n):
        s[i] = dq[i] - xi[i]
        acc_phi += q[i]
        acc_w += dq[i]
        acc_u += xi[i]
        acc_du += dxi[i]
        acc_s += s[i]
        phi[i] = acc_phi
        w[i] = acc_w
        u[i] = acc_u
        du[i] = acc_du
        ps[i] = acc_s
    # R in absolute angles: column c has va[c] in its first row and vb[c] in its second
    va = ws[6 * n : 6 * n + p]
    vb = ws[6 * n + p : 6 * n + 2 * p]
    yts = ws[6 * n + 2 * p : 6 * n + 3 * p]
    col = 0
    for i in range(n):
        va[col] = du[i]  # K_i: du_i in row i, -du_{i-1} in row i-1
        if i > 0:
            vb[col] = -du[i - 1]
            yts[col] = du[i] * ps[i] - du[i - 1] * ps[i - 1]
        else:
            vb[col] = 0.0
            yts[col] = du[i] * ps[i]
        col += 1
        for j in range(i + 1, n):  # b_ij: rows i and j
            d = phi[i] - phi[j]
            c = math.cos(d)
            sn = math.sin(d)
            va[col] = c * du[j] + sn * w[j] * u[j]
            vb[col] = c * du[i] - sn * w[i] * u[i]
            yts[col] = va[col] * ps[i] + vb[col] * ps[j]
            col += 1
    for i in range(n):  # a_i: row i
        va[col] = gravity * math.cos(phi[i])
        vb[col] = 0.0
        yts[col] = va[col] * ps[i]
        col += 1
    norm2 = 0.0
    for c in range(p):
        norm2 += yts[c] * yts[c]
    norm = math.sqrt(norm2)
    scale = gamma / norm if norm > threshold else gamma / threshold
    for i in range(n):
        r[i] = 0.0
    col = 0
    for i in range(n):
        th = theta0[t0 + col] - scale * yts[col]
        r[i] += th * va[col]
        if i > 0:
            r[i - 1] += th * vb[col]
        col += 1
        for j in range(i + 1, n):
            th = theta0[t0 + col] - scale * yts[col]
            r[i] += th * va[col]
            r[j] += th * vb[col]
            col += 1
    for i in range(n):
        r[i] += (theta0[t0 + col] - scale * yts[col]) * va[col]
        col += 1
    acc = 0.0
    for k in range(n - 1, -1, -1):  # Y Theta_hat = S^T r
        acc += r[k]
        model[k] = acc


@_jit
def _gravity_torque(theta: np.ndarray, t0: int, gravity: float, n: int, q: np.ndarray, out: np.ndarray) -> None:
    """g(q) = S^T (gravity a_i cos phi_i) into ``out``; Theta at ``theta[t0:]``."""
    a0 = t0 + n * (n + 1) // 2
    acc_phi = 0.0
    for i in range(n):
        acc_phi += q[i]
        out[i] = gravity * theta[a0 + i] * math.cos(acc_phi)
    acc = 0.0
    for k in range(n - 1, -1, -1):
        acc += out[k]
        out[k] = acc


@_jit
def _div(a: float, b: float) -> float:
    """a / b, with IEEE's answer for b = 0 (inf or NaN) where compiled code would raise."""
    if b == 0.0:
        return math.copysign(math.inf, a) * math.copysign(1.0, b) if a != 0.0 and a == a else math.nan
    return a / b


FD_WS_EXTRA = 6  # the forward dynamics' scratch is n^2 + FD_WS_EXTRA n floats (_fd_prepare)


@_jit
def _fd_prepare(plant: np.ndarray, q: np.ndarray, dq: np.ndarray, ws: np.ndarray) -> None:
    """The torque-free part of the forward dynamics at (q, dq) into ``ws`` (n^2 + 6 n floats): ``[cos phi,
    sin phi, w = S q', bias = g + h (absolute angles), rhs, L (n x n, the Cholesky factor of D)]``,
    with one cosine and one sine per link (the differences by the difference formulas)."""
    n = int(plant[P_N])
    gravity = plant[P_GRAVITY]
    a0 = P_THETA + n * (n + 1) // 2
    d0 = 5 * n  # L, row-major n x n
    acc_phi = acc_w = 0.0
    for i in range(n):
        acc_phi += q[i]
        acc_w += dq[i]
        ws[i] = math.cos(acc_phi)
        ws[n + i] = math.sin(acc_phi)
        ws[2 * n + i] = acc_w
        ws[3 * n + i] = gravity * plant[a0 + i] * ws[i]
    col = P_THETA
    for i in range(n):
        k_next = plant[col + n - i] if i + 1 < n else 0.0  # K_{i+1} starts the next row
        ws[d0 + i * n + i] = plant[col] - k_next  # J_i = K_i - K_{i+1}
        col += 1
        for j in range(i + 1, n):
            b = plant[col]
            c = ws[i] * ws[j] + ws[n + i] * ws[n + j]  # cos(phi_i - phi_j)
            sd = ws[n + i] * ws[j] - ws[i] * ws[n + j]  # sin(phi_i - phi_j)
            ws[d0 + i * n + j] = b * c
            ws[d0 + j * n + i] = b * c
            ws[3 * n + i] += b * sd * ws[2 * n + j] * ws[2 * n + j]  # h_i = sum_j b_ij sin(phi_i - phi_j) w_j^2
            ws[3 * n + j] -= b * sd * ws[2 * n + i] * ws[2 * n + i]
            col += 1
    for j in range(n):  # Cholesky D = L L^T, L in the lower triangle of d
        acc = ws[d0 + j * n + j]
        for k in range(j):
            acc -= ws[d0 + j * n + k] * ws[d0 + j * n + k]
        ljj = math.sqrt(acc) if acc >= 0.0 else math.nan  # NaN: not positive definite, as plain Python's
        ws[d0 + j * n + j] = ljj
        for i in range(j + 1, n):
            acc = ws[d0 + i * n + j]
            for k in range(j):
                acc -= ws[d0 + i * n + k] * ws[d0 + j * n + k]
            ws[d0 + i * n + j] = _div(acc, ljj)


@_jit
def _fd_solve(plant: np.ndarray, dq: np.ndarray, tau: np.ndarray, ddq: np.ndarray, ws: np.ndarray) -> None:
    """q'' = M^-1 (tau - C q' - g - F q') into ``ddq`` (rad/s^2) from :func:`_fd_prepare`'s ``ws``: D phi''
    = S^-T (tau - F q') - bias, then q'' = S^-1 phi''. A singular D gives inf or NaN, never an exception."""
    n = int(plant[P_N])
    f0 = P_THETA + n * (n + 3) // 2
    d0 = 5 * n
    for i in range(n):  # S^-T (tau - F q'), minus gravity and h in absolute angles
        y = tau[i] - plant[f0 + i] * dq[i]
        if i + 1 < n:
            y -= tau[i + 1] - plant[f0 + i + 1] * dq[i + 1]
        ws[4 * n + i] = y - ws[3 * n + i]
    for i in range(n):  # L z = rhs
        acc = ws[4 * n + i]
        for k in range(i):
            acc -= ws[d0 + i * n + k] * ws[4 * n + k]
        ws[4 * n + i] = _div(acc, ws[d0 + i * n + i])
    for i in range(n - 1, -1, -1):  # L^T phi'' = z
        acc = ws[4 * n + i]
        for k in range(i + 1, n):
            acc -= ws[d0 + k * n + i] * ws[4 * n + k]
        ws[4 * n + i] = _div(acc, ws[d0 + i * n + i])
    prev = 0.0
    for i in range(n):  # q'' = S^-1 phi''
        ddq[i] = ws[4 * n + i] - prev
        prev = ws[4 * n + i]


@_jit
def _plant_step(plant: np.ndarray, x: np.ndarray, tau: np.ndarray, dt: float, ws: np.ndarray) -> None:
    n = int(plant[P_N])
    ddq = ws[:n]
    _fd_prepare(plant, x[:n], x[n : 2 * n], ws[n:])
    _fd_solve(plant, x[n : 2 * n], tau, ddq, ws[n:])
    for i in range(n):
        v = x[n + i] + dt * ddq[i]
        x[n + i] = v
        x[i] = x[i] + dt * v


@_jit_entry("void(f8[:], f8[:], f8[:], f8)")
def plant_step(plant: np.ndarray, x: np.ndarray, tau: np.ndarray, dt: float) -> None:
    """One semi-implicit Euler step of dt (s) under joint torque ``tau`` (N m, (n,)); updates q, dq in ``x``."""
    n = int(plant[P_N])
    _plant_step(plant, x, tau, dt, np.empty(n * n + (FD_WS_EXTRA + 1) * n))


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


# -- the compiled wall (fast-wall): here, as numba's cache checks only the file a function is in --

W_X0 = 0  # wall (pack_wall): the face x (m); the wall occupies x >= W_X0 within [y_min, y_max]
W_Y_MIN = 1  # m
W_Y_MAX = 2  # m
W_DEPTH = 3  # m, depth of the slab behind the face
W_RADIUS = 4  # end-effector circle radius (m)
W_MU = 5  # Coulomb friction coefficient
W_OMEGA = 6  # contact natural frequency (rad/s): stiffness = m_eff omega^2
W_ZETA = 7  # contact damping ratio: damping = 2 zeta m_eff omega
W_SUBSTEPS = 8  # integration substeps per call
W_ENABLED = 9  # 1.0: there is a wall
W_HEAD = 10  # then the link lengths (n)

C_FX, C_FY = 0, 1  # contact (out of wall_step): force of the wall on the end effector averaged over the step (N)
C_IN_CONTACT = 2  # 1.0: the circle overlapped the wall in some substep
C_PEN = 3  # overlap at the start of the last substep (m)
C_ANCHOR_X, C_ANCHOR_Y = 4, 5  # stick anchor (m, world frame), carried between calls
C_ANCHORED = 6  # 1.0: the anchor is set (the contact persists)
C_HEAD = 7  # then tau_e (n) = -J^T F averaged over the step (N m)


@_jit
def _wall_geometry(wall: np.ndarray, n: int, fd: np.ndarray, g: np.ndarray) -> float:
    """Overlap (m, <= 0: apart) of the end-effector circle with the wall slab, at :func:`_fd_prepare`'s
    ``fd``. Writes ``g = [ex, ey, vx, vy, nx, ny, J^T n (n), J^T t (n)]``: the centre (m), its velocity
    (m/s), the wall's outward normal at the nearest point and the joint torques of unit forces along
    the normal and the tangent ``t = (-n_y, n_x)``."""
    l0 = W_HEAD
    ex = ey = vx = vy = 0.0
    for i in range(n):
        ex += wall[l0 + i] * fd[i]
        ey += wall[l0 + i] * fd[n + i]
        vx -= fd[2 * n + i] * wall[l0 + i] * fd[n + i]
        vy += fd[2 * n + i] * wall[l0 + i] * fd[i]
    r = wall[W_RADIUS]
    x0 = wall[W_X0]
    py = min(max(ey, wall[W_Y_MIN]), wall[W_Y_MAX])
    if ex >= x0 and py == ey:  # centre inside the slab: the face is the nearest exit
        nx, ny = -1.0, 0.0
        pen = r + (ex - x0)
    else:
        px = min(max(ex, x0), x0 + wall[W_DEPTH])
        dx, dy = ex - px, ey - py
        dist = math.sqrt(dx * dx + dy * dy)
        pen = r - dist
        nx, ny = (dx / dist, dy / dist) if dist > 0.0 else (-1.0, 0.0)
    g[0], g[1], g[2], g[3], g[4], g[5] = ex, ey, vx, vy, nx, ny
    tx, ty = -ny, nx
    acc_n = acc_t = 0.0  # J[:, k] = sum_{i >= k} l_i (-sin phi_i, cos phi_i)
    for k in range(n - 1, -1, -1):
        jx, jy = -wall[l0 + k] * fd[n + k], wall[l0 + k] * fd[k]
        acc_n += jx * nx + jy * ny
        acc_t += jx * tx + jy * ty
        g[6 + k] = acc_n
        g[6 + n + k] = acc_t
    return pen


@_jit
def _wall_ws(n: int) -> int:
    return 6 + 6 * n + n * n + FD_WS_EXTRA * n


@_jit_entry("void(f8[:], f8[:], f8[:], f8[:], f8, f8[:])")
def wall_step(plant: np.ndarray, wall: np.ndarray, x: np.ndarray, tau: np.ndarray, dt: float, c: np.ndarray) -> None:
    """One step of dt (s) of the chain against the wall: :func:`_wall_step` with its own scratch."""
    _wall_step(plant, wall, x, tau, dt, c, np.empty(_wall_ws(int(plant[P_N]))))


@_jit
def _wall_step(
    plant: np.ndarray, wall: np.ndarray, x: np.ndarray, tau: np.ndarray, dt: float, c: np.ndarray, ws: np.ndarray
) -> None:
    """One step of dt (s) of the chain against the wall in ``wall[W_SUBSTEPS]`` semi-implicit Euler
    substeps, each under ``tau + J^T F`` (the contact model: :mod:`teleop.shared.model.contact`).

    Updates q, dq in ``x``; writes the step's mean force, contact flag, last overlap and mean
    tau_e = -J^T F into ``c`` (``C_*``, zeros to start; it carries the stick anchor between calls).
    In contact the unit-force responses are two more solves of the same factor. J^T n = 0 (an arm
    stretched at the wall) gives a non-finite state, never an exception.
    """
    n = int(plant[P_N])
    m = int(wall[W_SUBSTEPS])
    h = dt / m
    omega, zeta, mu = wall[W_OMEGA], wall[W_ZETA], wall[W_MU]
    g = ws[: 6 + 2 * n]
    ddq = ws[6 + 2 * n : 6 + 3 * n]
    a_n = ws[6 + 3 * n : 6 + 4 * n]
    a_t = ws[6 + 4 * n : 6 + 5 * n]
    tau_u = ws[6 + 5 * n : 6 + 6 * n]
    scratch = ws[6 + 6 * n :]
    q, dq = x[:n], x[n : 2 * n]
    sfx = sfy = 0.0
    touched = 0.0
    for k in range(n):
        c[C_HEAD + k] = 0.0
    pen = 0.0
    for _ in range(m):
        _fd_prepare(plant, q, dq, scratch)
        _fd_solve(plant, dq, tau, ddq, scratch)
        pen = _wall_geometry(wall, n, scratch, g)
        fx = fy = 0.0
        if wall[W_ENABLED] != 0.0 and pen > 0.0:
            touched = 1.0
            ex, ey, vx, vy, nx, ny = g[0], g[1], g[2], g[3], g[4], g[5]
            tx, ty = -ny, nx
            for k in range(n):  # the response to a unit normal force, then to a unit tangential one
                tau_u[k] = tau[k] + g[6 + k]
            _fd_solve(plant, dq, tau_u, a_n, scratch)
            for k in range(n):
                tau_u[k] = tau[k] + g[6 + n + k]
            _fd_solve(plant, dq, tau_u, a_t, scratch)
            inv_n = inv_t = 0.0
            for k in range(n):
                a_n[k] -= ddq[k]
                a_t[k] -= ddq[k]
                inv_n += g[6 + k] * a_n[k]
                inv_t += g[6 + n + k] * a_t[k]
            m_n, m_t = _div(1.0, inv_n), _div(1.0, inv_t)
            fn = m_n * (omega * omega * pen - 2.0 * zeta * omega * (vx * nx + vy * ny))
            if fn < 0.0:
                fn = 0.0
            if c[C_ANCHORED] == 0.0:
                c[C_ANCHOR_X], c[C_ANCHOR_Y], c[C_ANCHORED] = ex, ey, 1.0
            slip = (ex - c[C_ANCHOR_X]) * tx + (ey - c[C_ANCHOR_Y]) * ty
            k_t = m_t * omega * omega
            ft = -k_t * slip - 2.0 * zeta * omega * m_t * (vx * tx + vy * ty)
            cap = mu * fn
            if abs(ft) > cap:  # slip: the anchor follows so that the spring alone carries the cap
                ft = cap if ft > 0.0 else -cap
                back = _div(-ft, k_t)
                c[C_ANCHOR_X], c[C_ANCHOR_Y] = ex - back * tx, ey - back * ty
            for k in range(n):
                ddq[k] += fn * a_n[k] + ft * a_t[k]
                c[C_HEAD + k] -= (fn * g[6 + k] + ft * g[6 + n + k]) / m
            fx, fy = fn * nx + ft * tx, fn * ny + ft * ty
        else:
            c[C_ANCHORED] = 0.0
            pen = 0.0
        sfx += fx
        sfy += fy
        for i in range(n):
            v = dq[i] + h * ddq[i]
            dq[i] = v
            q[i] = q[i] + h * v
    c[C_FX] = sfx / m
    c[C_FY] = sfy / m
    c[C_IN_CONTACT] = touched
    c[C_PEN] = pen


# -- the whole scenario (the simulator's kernel engine; here for the wall's reason) -------------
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
    (steps, 9 n + 4) and ``rows_r`` (steps, 8 n + 6) and each side's final state into ``states``
    (2, V_HEAD + 3 n + 1).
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
        _station_row(k, t, n, 0, st_l, cp_l, rows_l, hh_l, co_l, c_l, ws_l)
        cur_r = _station_sample(k, t, dt, n, 1, st_r, cp_r, g_r, ho_r, sa_r, dist, op, to_remote, cur_r, rows_l, hh_l,
                                xp_r, xc_r, co_r, dt_r, dq_r, rt_r, rv_r, ws_r)  # fmt: skip
        _station_plant(dt, n, st_r, cp_r, pl_r, wall, xp_r, c_r, ws_r)
        _station_row(k, t, n, 1, st_r, cp_r, rows_r, hh_r, co_r, c_r, ws_r)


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
        _station_row(k - 1, (k - 1) * dt, n, 1, st_r, cp_r, rows_r, hh_r, co_r, c_r, ws_r)
    if k >= steps:
        return
    t = k * dt
    sched[0, 0] = _station_sample(k, t, dt, n, 0, st_l, cp_l, params[H_GAINS], params[H_HOLD], params[H_SAFETY],
                                  dist, op, to_local, sched[0, 0], rows_r, hh_r, xp_l, xc_l, co_l, dts_l, dqs_l, rts_l,
                                  rvs_l, ws_l)  # fmt: skip
    _station_plant(dt, n, st_l, cp_l, params[H_PLANT], wall, xp_l, c_l, ws_l)
    _station_row(k, t, n, 0, st_l, cp_l, rows_l, hh_l, co_l, c_l, ws_l)
    sched[0, 1] = _station_sample(k, t, dt, n, 1, st_r, cp_r, params[H_GAINS + 1], params[H_HOLD + 1],
                                  params[H_SAFETY + 1], dist, op, to_remote, sched[0, 1], rows_l, hh_l, xp_r, xc_r,
                                  co_r, dts_r, dqs_r, rts_r, rvs_r, ws_r)  # fmt: skip
    for i in range(n):  # the torque on each body, as ArmWorld.step applies the joint torques: tau_i - tau_{i+1}
        io[3 * n + 2 + i] = net_r[i] - (net_r[i + 1] if i + 1 < n else 0.0)


# -- packing (Python) ----------------------------------------------------------------------


def _n_from_p(p: int) -> int:
    n = int(round((math.sqrt(9.0 + 8.0 * p) - 3.0) / 2.0))
    if n < 1 or n_params(n) != p:
        raise ValueError(f"Theta0 has {p} entries: not n (n + 3) / 2 for any number of joints n")
    return n


def pack_plant(model: ChainModel) -> np.ndarray:
    """``[n, gravity, Theta (p), friction (n)]`` of a chain, float64 (the model plant's truth)."""
    _compile_if_cold()
    return np.concatenate(([float(model.n), model.gravity], model.theta, model.friction)).astype(np.float64)


def pack_gains(
    kind: int, theta0: Sequence[float], gravity: float, torque_limit: Sequence[float] | None, **values: float
) -> np.ndarray:
    """The gains array of a law of ``kind`` (:data:`LAW1` ... :data:`HOLD`): n from the length of Theta0.

    ``values`` by name: lam, k_t, k_s, k_d, sigma, s_exp (rho or beta), gamma, threshold, d, eps,
    e0, s0, k_p, b, damping (the ones a kind does not read stay 0).
    """
    _compile_if_cold()
    th = np.asarray(theta0, dtype=np.float64)
    n = _n_from_p(th.shape[0])
    head = np.zeros(G_HEAD + n)
    head[G_KIND] = kind
    head[G_N] = n
    head[G_GRAVITY] = gravity
    for name, value in values.items():
        head[G_LAM + _GAIN_NAMES.index(name)] = value
    if torque_limit is not None:
        if len(torque_limit) != n:
            raise ValueError(f"torque_limit must have {n} entries (one per joint), got {len(torque_limit)}")
        head[G_HAS_LIMIT] = 1.0
        head[G_HEAD:] = torque_limit
    return np.concatenate((head, th))


def pack_wall(
    lengths: Sequence[float], *, x: float, y_min: float, y_max: float, depth: float, radius: float, mu: float,
    omega: float, zeta: float, substeps: int, enabled: bool = True,
) -> np.ndarray:  # fmt: skip
    """The ``wall`` array of :func:`wall_step` (layout ``W_*``, then the n link lengths in m)."""
    if substeps < 1:
        raise ValueError(f"pack_wall: substeps must be >= 1, got {substeps}")
    head = [x, y_min, y_max, depth, radius, mu, omega, zeta, float(substeps), 1.0 if enabled else 0.0]
    return np.array([*head, *lengths], dtype=np.float64)


def pack_safety(
    q_min: Sequence[float], q_max: Sequence[float], torque_limit: Sequence[float], *, soft_margin: float,
    soft_stiffness: float, soft_damping: float, max_step: float,
) -> np.ndarray:  # fmt: skip
    """The ``safety`` array of :func:`coupled`: the soft zone, the rate limit (N m per tick), the
    hard joint limits (rad, n each) and the side's torque limit (N m, n)."""
    n = len(torque_limit)
    if len(q_min) != n or len(q_max) != n:
        raise ValueError(f"pack_safety: q_min, q_max and torque_limit must have {n} entries")
    head = [soft_margin, soft_stiffness, soft_damping, max_step]
    return np.array([*head, *q_min, *q_max, *torque_limit], dtype=np.float64)


def pack_state(
    q: Sequence[float] | np.ndarray,
    dq: Sequence[float] | np.ndarray,
    e: Sequence[float] | np.ndarray | None = None,
    de: Sequence[float] | np.ndarray | None = None,
    w0: Sequence[float] | np.ndarray | None = None,
    tau_extra: Sequence[float] | np.ndarray | None = None,
) -> np.ndarray:
    """``x = [q, dq, e, de, w0, tau_extra]`` (6 n,), float64; omitted parts are zero."""
    n = len(q)
    parts = [q, dq, e, de, w0, tau_extra]
    x = np.zeros(6 * n)
    for k, part in enumerate(parts):
        if part is not None:
            if len(part) != n:
                raise ValueError(f"pack_state: every part must have {n} entries, got {len(part)}")
            x[k * n : (k + 1) * n] = part
    return x


# -- warming the cache ---------------------------------------------------------------------

_ENTRY_POINTS = ("law_torque", "plant_step", "tick", "coupled", "wall_step")
ENGINE_COLD_COMPILE_S = 40.0  # s: a cold compile of an engine's entry point, 29-68 s measured on the 2-core VM
_warm_lock = threading.Lock()
_warmed: set[str] = set()  # what warm, warm_engine and warm_hybrid did in this process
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
    plants, rows = _zeros(2, 2 + 5 + n), _zeros(2, E_HEAD + 8 * n)
    plants[:, P_N] = n
    none = np.zeros((1, 2), dtype=np.int64)
    run_scenario(0, 1e-3, plants, rows, rows, rows, rows, rows[0], rows[0], rows[0], none, none,
                 _zeros(0, 9 * n + 4), _zeros(0, 8 * n + 6), _zeros(2, V_HEAD + 3 * n + 1))  # fmt: skip


def warm_engine(stream: TextIO | None = None) -> float:
    """As :func:`warm` for :func:`run_scenario` alone (a run of no ticks), with ``compiling the numba
    kernel engine (first run, up to ~N s)...``."""
    notice = f"compiling the numba kernel engine (first run, up to ~{ENGINE_COLD_COMPILE_S:.0f} s)..."
    return _warm_once("engine", notice, ("run_scenario",), _run_engine, stream)


def _run_hybrid() -> None:
    n = 2
    params = _zeros(H_ROWS, E_HEAD + 8 * n)
    params[H_PLANT : H_PLANT + 2, P_N] = n
    hybrid_tick(0, 0, 1e-3, params, np.zeros((2, 2), dtype=np.int64), _zeros(1, 9 * n + 4), _zeros(1, 8 * n + 6),
                _zeros(2, V_HEAD + 3 * n + 1), _zeros(2, 1), _zeros(2, hybrid_work_width(n)), _zeros(2, 4, n + 3),
                _zeros(4 * n + 2))  # fmt: skip


def warm_hybrid(stream: TextIO | None = None) -> float:
    """As :func:`warm` for :func:`hybrid_tick` alone (tick 0 of a run of no ticks), with ``compiling
    the numba hybrid engine (first run, up to ~N s)...``."""
    notice = f"compiling the numba hybrid engine (first run, up to ~{ENGINE_COLD_COMPILE_S:.0f} s)..."
    return _warm_once("hybrid", notice, ("hybrid_tick",), _run_hybrid, stream)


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
    here = os.path.dirname(os.path.abspath(__file__))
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
