"""The compiled wall (``physics = "fast-wall"``): the chain against a penalty wall with Coulomb
friction and a stick anchor, substepped (``wall`` offsets ``W_*``, contact output ``C_*``)."""

from __future__ import annotations

import math

import numpy as np
from teleop.shared.model.kernel._build import _jit, _jit_entry
from teleop.shared.model.kernel.dynamics import FD_WS_EXTRA, P_N, _div, _fd_prepare, _fd_solve

# -- the compiled wall (fast-wall) ------------------------------------------------------------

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
