"""The chain's dynamics for n joints: gravity, forward dynamics (the model term in the regressor
form of docs/PAPER.md, "n joints") and one semi-implicit Euler step, on the ``plant`` array
``[n, gravity, Theta (p), friction (n)]`` (offsets ``P_*``, :func:`~teleop.shared.model.kernel.packing.pack_plant`)."""

from __future__ import annotations

import math

import numpy as np
from teleop.shared.model.kernel._build import _jit, _jit_entry

# -- layouts -------------------------------------------------------------------------------

LAW1, LAW2, PDD, HOLD = 1, 2, 3, 4
"""Kinds of law in ``gains[G_KIND]``: Law 1, Law 2, PD+d, the safe hold."""

P_N, P_GRAVITY, P_THETA = 0, 1, 2  # plant: n, gravity, Theta from P_THETA, then friction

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
