"""The paper's control laws as pure functions with frozen gains (Dao, Nguyen, Liu 2021).

Every law maps the arm's own state and the coordination error to a joint torque:

* ``q, dq``: own joint positions (rad) and velocities (rad/s), shape (2,).
* ``e``: coordination error ``q_peer(t - T(t)) - q`` (rad), shape (2,), where ``q_peer`` is
  the newest sample received from the other side (``e_l``, ``e_r`` of docs/PAPER.md).
* ``de``: its time derivative (rad/s): the receiver's estimate of d/dt of the delayed
  peer position minus ``dq`` (see :class:`teleop.shared.protocol.link.StreamDerivative` for the estimate).

The laws hold no state: the robust terms of eq. 18-19 are algebraic in ``s`` and ``Y``.
All vectors are plain float tuples (fast for two joints, see ``docs/FACTS.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Protocol

from teleop.shared.model.arm import (
    GRAVITY,
    Theta,
    Vec2,
    gravity_torque,
    regressor,
    regressor_times,
    regressor_transpose_times,
)


def signed_power(x: float, a: float) -> float:
    """psi(x)^a = |x|^a sign(x) for one component."""
    if x > 0.0:
        return x**a
    if x < 0.0:
        return -((-x) ** a)
    return 0.0


def smooth_signed_power(x: float, a: float, x0: float) -> float:
    """psi(x)^a regularised inside a boundary layer of width ``x0``: x (x^2 + x0^2)^((a - 1) / 2).

    **Choice** (the paper's k_s psi(s)^beta has an infinite slope at s = 0, and stepped at a
    fixed rate it makes the torque chatter at half the tick rate): smooth everywhere, odd,
    monotone, equal to psi(x)^a up to a factor (1 + x0^2 / x^2)^((a - 1) / 2) -> 1 for
    |x| >> x0, and linear with the bounded slope x0^(a - 1) (its largest) at x = 0.
    ``x0 = 0`` gives the paper's psi(x)^a exactly. ``x0`` is ``s0`` in the gains (rad/s).
    """
    if x0 <= 0.0:
        return signed_power(x, a)
    return x * (x * x + x0 * x0) ** (0.5 * (a - 1.0))


def regularised_power(x: float, dx: float, a: float, x0: float) -> tuple[float, float]:
    """phi = psi(x)^a and its time derivative, continued linearly for |x| < x0.

    The paper's phi' = a |x|^(a-1) x' is unbounded at x = 0 (a < 1). **Choice**: inside
    |x| < x0 we use the chord phi = x0^(a-1) x, which is continuous with psi(x)^a at
    |x| = x0 and has the bounded slope x0^(a-1). ``x0`` is ``e0`` in the gains (rad).

    Returns:
        (phi, dphi) for one component.
    """
    ax = abs(x)
    if ax < x0:
        slope = x0 ** (a - 1.0)
        return slope * x, slope * dx
    return math.copysign(ax**a, x), a * ax ** (a - 1.0) * dx


def robust_theta(y_t_s: Theta, gamma: float, threshold: float) -> Theta:
    """delta Theta of eq. 18: -gamma Y^T s / |Y^T s| outside the boundary layer, linear inside.

    Args:
        y_t_s: Y^T s, shape (5,).
        gamma: bound on |Theta - Theta0| (same units as Theta).
        threshold: boundary-layer width beta_i of eq. 18.
    """
    norm = math.sqrt(sum(v * v for v in y_t_s))
    scale = gamma / norm if norm > threshold else gamma / threshold
    return (
        -scale * y_t_s[0],
        -scale * y_t_s[1],
        -scale * y_t_s[2],
        -scale * y_t_s[3],
        -scale * y_t_s[4],
    )


def robust_disturbance(s: Vec2, d: float, eps: float) -> Vec2:
    """delta w of eq. 19: d s / |s| outside the boundary layer |s| <= eps, (d / eps) s inside."""
    norm = math.hypot(s[0], s[1])
    scale = d / norm if norm > eps else d / eps
    return (scale * s[0], scale * s[1])


def saturate(tau: Vec2, limit: Vec2 | None) -> Vec2:
    """Clip each joint torque to [-limit_i, limit_i] (N m); ``None`` means no limit."""
    if limit is None:
        return tau
    return (
        max(-limit[0], min(limit[0], tau[0])),
        max(-limit[1], min(limit[1], tau[1])),
    )


class LawOutput(NamedTuple):
    """What a law computed in one step (a NamedTuple: cheap to build on the tick).

    Attributes:
        tau: joint torque (N m), after saturation.
        s: sliding variable (rad/s); for PD+d the velocity is reported.
        saturated: True when the torque limit clipped any joint.
    """

    tau: Vec2
    s: Vec2
    saturated: bool


class Law(Protocol):
    """A control law: torque from own state and coordination error."""

    @property
    def name(self) -> str: ...

    def step(self, q: Vec2, dq: Vec2, e: Vec2, de: Vec2, w0: Vec2) -> LawOutput:
        """One evaluation; ``w0`` is the nominal disturbance w_i0(t) (N m)."""
        ...


def _finish(tau: Vec2, s: Vec2, limit: Vec2 | None) -> LawOutput:
    clipped = saturate(tau, limit)
    return LawOutput(clipped, s, clipped != tau)


def sliding_model_term(
    q: Vec2, dq: Vec2, xi: Vec2, dxi: Vec2, theta0: Theta, gamma: float, threshold: float, gravity: float
) -> tuple[Vec2, Vec2]:
    """What both finite-time laws share: s = q' - xi and Y(q, q', xi, xi') Theta_hat.

    Theta_hat = Theta0 + delta Theta (eq. 18, from Y^T s). ``xi`` is the reference velocity:
    lambda phi(e) for Law 1, lambda e for Law 2 (rad/s), ``dxi`` its derivative (rad/s^2).

    Returns:
        (s in rad/s, the model torque Y Theta_hat in N m).
    """
    s = (dq[0] - xi[0], dq[1] - xi[1])
    y = regressor(q, dq, xi, dxi, gravity)
    dth = robust_theta(regressor_transpose_times(y, s), gamma, threshold)
    th = theta0
    theta_hat = (th[0] + dth[0], th[1] + dth[1], th[2] + dth[2], th[3] + dth[3], th[4] + dth[4])
    return s, regressor_times(y, theta_hat)


@dataclass(frozen=True, slots=True)
class FiniteTimeLaw:
    """Law 1: finite-time, delay-free (eqs. 11, 16-19).

    phi = psi(e)^sigma, s = q' - lambda phi,
    tau = Y(q, q', lambda phi, lambda phi') Theta_hat - k_t s - k_s psi(s)^rho - w_hat (psi(s)^rho smoothed
    inside |s| < s0, :func:`smooth_signed_power`),
    Theta_hat = Theta0 + delta Theta (eq. 18), w_hat = w0 + delta w (eq. 19).

    Attributes:
        theta0: nominal parameter vector the controller believes.
        lam, k_t, k_s: the paper's lambda (1/s), k_t (N m s/rad), k_s.
        sigma, rho: exponents in (0, 1) (paper's experiments: 0.5, 0.5; **choice** in simulation).
        gamma: robust parameter gain, must exceed |Theta - Theta0| (**choice**).
        theta_threshold: boundary layer beta_i of eq. 18 (**choice**).
        d: robust disturbance gain, must exceed max |w - w0| (N m, **choice**).
        eps: boundary layer eps_i of eq. 19 (rad/s, **choice**).
        e0: linear region of phi near e = 0 (rad), see :func:`regularised_power`.
        s0: boundary layer of the k_s psi(s)^rho term (rad/s), see :func:`smooth_signed_power`
            (**choice** by measurement, 0.2: docs/PAPER.md; 0 is the paper's term, which chatters).
        torque_limit: per-joint saturation (N m) or None.
        gravity: gravitational acceleration used in the regressor (m/s^2).
    """

    theta0: Theta
    lam: float = 2.0
    k_t: float = 20.0
    k_s: float = 40.0
    sigma: float = 0.5
    rho: float = 0.5
    gamma: float = 0.6
    theta_threshold: float = 0.1
    d: float = 2.0
    eps: float = 0.05
    e0: float = 1e-3
    s0: float = 0.2
    torque_limit: Vec2 | None = None
    gravity: float = GRAVITY
    name: str = "law1"

    def step(self, q: Vec2, dq: Vec2, e: Vec2, de: Vec2, w0: Vec2) -> LawOutput:
        """Torque of eq. 16 with the robust terms of eqs. 18-19 (N m)."""
        phi1, dphi1 = regularised_power(e[0], de[0], self.sigma, self.e0)
        phi2, dphi2 = regularised_power(e[1], de[1], self.sigma, self.e0)
        lam = self.lam
        s, model = sliding_model_term(
            q, dq, (lam * phi1, lam * phi2), (lam * dphi1, lam * dphi2), self.theta0, self.gamma,
            self.theta_threshold, self.gravity,
        )  # fmt: skip
        dw = robust_disturbance(s, self.d, self.eps)
        tau = (
            model[0] - self.k_t * s[0] - self.k_s * smooth_signed_power(s[0], self.rho, self.s0) - w0[0] - dw[0],
            model[1] - self.k_t * s[1] - self.k_s * smooth_signed_power(s[1], self.rho, self.s0) - w0[1] - dw[1],
        )
        return _finish(tau, s, self.torque_limit)


@dataclass(frozen=True, slots=True)
class DelayedFiniteTimeLaw:
    """Law 2: finite-time with time-varying delay (eqs. 40-41, read as in docs/PAPER.md).

    s = q' - lambda e,
    tau = Y(q, q', lambda e, lambda e') Theta_hat - k_t s + k_d e' - k_s psi(s)^beta (psi(s)^beta smoothed
    inside |s| < s0, :func:`smooth_signed_power`),
    Theta_hat = Theta0 + delta Theta of eq. 18. The printed eq. 41 has "M_hat lambda q'";
    only M_hat lambda e' gives the closed loop of eq. 42, so that is the reading.

    Attributes:
        theta0: nominal parameter vector.
        lam, k_t, k_s, k_d: the paper's simulation gains 3, 15, 45, 5.
        beta: exponent of psi(s) (paper: 0.5).
        gamma, theta_threshold: robust parameter term of eq. 18 (**choice**).
        s0: boundary layer of the k_s psi(s)^beta term (rad/s), see :func:`smooth_signed_power`
            (**choice** by measurement, 0.2: docs/PAPER.md; 0 is the paper's term, which chatters).
        torque_limit: per-joint saturation (N m) or None.
        gravity: m/s^2.
    """

    theta0: Theta
    lam: float = 3.0
    k_t: float = 15.0
    k_s: float = 45.0
    k_d: float = 5.0
    beta: float = 0.5
    gamma: float = 0.6
    theta_threshold: float = 0.1
    s0: float = 0.2
    torque_limit: Vec2 | None = None
    gravity: float = GRAVITY
    name: str = "law2"

    def step(self, q: Vec2, dq: Vec2, e: Vec2, de: Vec2, w0: Vec2) -> LawOutput:
        """Torque of eq. 41 (N m); ``w0`` is unused (Law 2 has no disturbance estimate)."""
        lam = self.lam
        s, model = sliding_model_term(
            q, dq, (lam * e[0], lam * e[1]), (lam * de[0], lam * de[1]), self.theta0, self.gamma,
            self.theta_threshold, self.gravity,
        )  # fmt: skip
        tau = (
            model[0] - self.k_t * s[0] + self.k_d * de[0] - self.k_s * smooth_signed_power(s[0], self.beta, self.s0),
            model[1] - self.k_t * s[1] + self.k_d * de[1] - self.k_s * smooth_signed_power(s[1], self.beta, self.s0),
        )
        return _finish(tau, s, self.torque_limit)


@dataclass(frozen=True, slots=True)
class PDdLaw:
    """PD+d baseline (Nuno et al.): delayed position coupling, damping, gravity compensation.

    tau = k_p e - b q' + g_hat(q), with g_hat from the nominal Theta0. No model beyond
    gravity, no velocities across the channel. Delay-robust when 4 b_l b_r > (T_l^2 + T_r^2) k_p^2
    with round-trip bounds T (Nuno, Ortega, Basanez 2008).

    Attributes:
        theta0: nominal parameters (only T4, T5 are used, for gravity).
        k_p: coupling stiffness (N m/rad, **choice**: 40).
        b: damping (N m s/rad, **choice**: 20).
        torque_limit: per-joint saturation (N m) or None.
        gravity: m/s^2.
    """

    theta0: Theta
    k_p: float = 40.0
    b: float = 20.0
    torque_limit: Vec2 | None = None
    gravity: float = GRAVITY
    name: str = "pdd"

    def step(self, q: Vec2, dq: Vec2, e: Vec2, de: Vec2, w0: Vec2) -> LawOutput:
        """Torque k_p e - b q' + g_hat(q) (N m); ``de`` and ``w0`` are unused."""
        g1, g2 = gravity_torque(self.theta0, q, self.gravity)
        tau = (self.k_p * e[0] - self.b * dq[0] + g1, self.k_p * e[1] - self.b * dq[1] + g2)
        return _finish(tau, dq, self.torque_limit)


def hold_torque(theta0: Theta, q: Vec2, dq: Vec2, *, damping: float, gravity: float = GRAVITY) -> Vec2:
    """Safe hold: nominal gravity compensation plus damping, no coupling (N m)."""
    g1, g2 = gravity_torque(theta0, q, gravity)
    return (g1 - damping * dq[0], g2 - damping * dq[1])
