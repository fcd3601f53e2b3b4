"""The n-link chain's dynamics in plain numpy: a test oracle, not product code.

The product integrates the chain with the compiled kernel (teleop.shared.model.kernel); these are
the same equations written densely (docs/PAPER.md, "n joints"), which the tests check against the
paper's closed form (tests/reference_2dof.py), against each other (the skew property, energy) and
against the kernel.
"""

from __future__ import annotations

import math

import numpy as np
from teleop.shared.model.chain import (
    GRAVITY,
    ChainModel,
    _diff,
    _s_matrix,
    _suffix,
    absolute,
    forward_kinematics,
    gravity_torque,
    mass_matrix,
    n_params,
    theta_parts,
)


def theta_layout(n: int) -> list[str]:
    """Names of Theta's entries in order: ``K1, b12, ..., b1n, K2, ..., Kn, a1, ..., an``."""
    names: list[str] = []
    for i in range(1, n + 1):
        names.append(f"K{i}")
        names.extend(f"b{i}{j}" if n < 10 else f"b{i}_{j}" for j in range(i + 1, n + 1))
    names.extend(f"a{i}" for i in range(1, n + 1))
    return names


def theta_from_paper(theta5: tuple[float, float, float, float, float] | np.ndarray) -> np.ndarray:
    """The paper's 2-DoF ``[T1, ..., T5]`` (section 3.1) as the chain's Theta for n = 2: the identity
    (the layout ``[K1, b12, K2, a1, a2]`` is the paper's entry by entry)."""
    out = np.array(theta5, dtype=np.float64)
    if out.shape != (n_params(2),):
        raise ValueError(f"Theta for 2 joints must have shape ({n_params(2)},), got {out.shape}")
    return out


def coriolis_matrix(theta: np.ndarray, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """Coriolis/centrifugal matrix C(q, q') = S^T C_abs S (kg m^2 / s), shape (n, n); M' - 2C is skew."""
    q = np.asarray(q, dtype=np.float64)
    n = q.shape[0]
    _, b, _ = theta_parts(theta, n)
    c_abs = b * np.sin(_diff(absolute(q))) * absolute(dq)[None, :]
    s = _s_matrix(n)
    return s.T @ c_abs @ s


def regressor(q: np.ndarray, dq: np.ndarray, xi: np.ndarray, dxi: np.ndarray, gravity: float = GRAVITY) -> np.ndarray:
    """Y(q, q', xi, xi') (n, p) with Y Theta = M(q) xi' + C(q, q') xi + g(q), for every Theta.

    Built as ``S^T R`` with R the regressor in absolute angles (rows = links): column K_i has
    ``u'_i`` in row i and ``-u'_{i-1}`` in row i-1 (K_i - K_{i+1} = J_i); column b_ij has
    ``cos(phi_i - phi_j) u'_j + sin(phi_i - phi_j) w_j u_j`` in row i and
    ``cos(phi_i - phi_j) u'_i - sin(phi_i - phi_j) w_i u_i`` in row j; column a_i has
    ``gravity cos phi_i`` in row i; here ``w = S q'``, ``u = S xi``, ``u' = S xi'``.
    """
    q = np.asarray(q, dtype=np.float64)
    n = q.shape[0]
    phi, w, u, du = absolute(q), absolute(dq), absolute(xi), absolute(dxi)
    r = np.zeros((n, n_params(n)))
    col = 0
    for i in range(n):
        r[i, col] = du[i]
        if i > 0:
            r[i - 1, col] = -du[i - 1]
        col += 1
        for j in range(i + 1, n):
            c, s = math.cos(phi[i] - phi[j]), math.sin(phi[i] - phi[j])
            r[i, col] = c * du[j] + s * w[j] * u[j]
            r[j, col] = c * du[i] - s * w[i] * u[i]
            col += 1
    r[np.arange(n), col + np.arange(n)] = gravity * np.cos(phi)
    return _suffix(r)


def forward_dynamics(model: ChainModel, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Joint accelerations q'' = M^-1 (tau - C q' - g - F q') (rad/s^2), shape (n,), for torque tau (N m)."""
    dq = np.asarray(dq, dtype=np.float64)
    th = model.theta
    rhs = (
        np.asarray(tau, dtype=np.float64)
        - coriolis_matrix(th, q, dq) @ dq
        - gravity_torque(th, q, model.gravity)
        - np.asarray(model.friction) * dq
    )
    m = mass_matrix(th, q)
    lower = np.linalg.cholesky(m)
    return np.linalg.solve(lower.T, np.linalg.solve(lower, rhs))


def integrate(
    model: ChainModel, q: np.ndarray, dq: np.ndarray, tau: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """One semi-implicit (symplectic) Euler step of length dt (s), velocity first (as the kernel's ``plant_step``)."""
    v = np.asarray(dq, dtype=np.float64) + dt * forward_dynamics(model, q, dq, tau)
    return np.asarray(q, dtype=np.float64) + dt * v, v


def integrate_rk4(
    model: ChainModel, q: np.ndarray, dq: np.ndarray, tau: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """One classical Runge-Kutta step (torque held constant over the step); for reference runs."""
    q = np.asarray(q, dtype=np.float64)
    dq = np.asarray(dq, dtype=np.float64)

    def f(qq: np.ndarray, vv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return vv, forward_dynamics(model, qq, vv, tau)

    k1q, k1v = f(q, dq)
    k2q, k2v = f(q + dt / 2 * k1q, dq + dt / 2 * k1v)
    k3q, k3v = f(q + dt / 2 * k2q, dq + dt / 2 * k2v)
    k4q, k4v = f(q + dt * k3q, dq + dt * k3v)
    return q + dt / 6 * (k1q + 2 * k2q + 2 * k3q + k4q), dq + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)


def energy(model: ChainModel, q: np.ndarray, dq: np.ndarray) -> float:
    """Total mechanical energy (J): 1/2 q'^T M q' + gravity sum_i a_i sin phi_i."""
    dq = np.asarray(dq, dtype=np.float64)
    _, _, a = theta_parts(model.theta, dq.shape[0])
    kinetic = 0.5 * dq @ mass_matrix(model.theta, q) @ dq
    return float(kinetic + model.gravity * a @ np.sin(absolute(q)))


def end_effector(model: ChainModel, q: np.ndarray) -> np.ndarray:
    """End-effector (tip of link n) position (m), shape (2,)."""
    return forward_kinematics(model, q)[-1]
