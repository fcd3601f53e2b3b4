"""The paper's 2-DoF arm and laws written out in closed form, as tuples: a test oracle, not product code.

This is the tuple implementation the project ran before the n-joint chain and the compiled kernel
replaced it (Dao, Nguyen, Liu 2021, section 3.1: the 2 x 5 regressor and Theta of the paper, the
laws of eqs. 16-19 and 40-41). The product has one implementation of the maths
(teleop.shared.model.chain and teleop.shared.model.kernel); the tests check it against this
independent transcription of the paper's equations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

from teleop.shared.model.chain import ChainModel

Vec2 = tuple[float, float]
Mat2 = tuple[tuple[float, float], tuple[float, float]]
Theta = tuple[float, float, float, float, float]
Regressor = tuple[Theta, Theta]  # two rows of five columns

GRAVITY = 9.8  # m/s^2, the paper's value


@dataclass(frozen=True, slots=True)
class ArmParams:
    """Physical parameters of a two-link planar arm (the truth a simulator integrates).

    Attributes:
        m1, m2: link masses (kg).
        I1, I2: link inertias about their centres of mass (kg m^2).
        l1, l2: link lengths (m).
        lc1, lc2: distance from each joint to its link's centre of mass (m).
        gravity: gravitational acceleration (m/s^2), acting along -y.
    """

    m1: float
    m2: float
    I1: float
    I2: float
    l1: float
    l2: float
    lc1: float
    lc2: float
    gravity: float = GRAVITY
    theta: Theta = field(init=False, repr=False, compare=False)
    """The true parameter vector Theta (docs/PAPER.md, section 3.1), derived at construction."""

    def __post_init__(self) -> None:
        for name in ("m1", "m2", "I1", "I2", "l1", "l2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"ArmParams.{name} must be finite and > 0, got {value}")
        for name, length in (("lc1", self.l1), ("lc2", self.l2)):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= length):
                raise ValueError(f"ArmParams.{name} must lie in [0, l], got {value}")
        if not (math.isfinite(self.gravity) and self.gravity >= 0.0):
            raise ValueError(f"ArmParams.gravity must be finite and >= 0, got {self.gravity}")
        object.__setattr__(self, "theta", theta_from_physical(self))

    @classmethod
    def uniform_links(cls, *, m: Vec2, inertia: Vec2, length: Vec2, gravity: float = GRAVITY) -> ArmParams:
        """Arm whose centres of mass sit at mid-link (the paper's assumption, lc = l / 2)."""
        return cls(
            m1=m[0],
            m2=m[1],
            I1=inertia[0],
            I2=inertia[1],
            l1=length[0],
            l2=length[1],
            lc1=length[0] / 2.0,
            lc2=length[1] / 2.0,
            gravity=gravity,
        )

    @property
    def reach(self) -> float:
        """Largest distance of the end effector from the base (m)."""
        return self.l1 + self.l2


def theta_from_physical(p: ArmParams) -> Theta:
    """Theta = [m1 lc1^2 + m2 (l1^2 + lc2^2) + I1 + I2, m2 l1 lc2, m2 lc2^2 + I2, m1 lc1 + m2 l1, m2 lc2]."""
    return (
        p.m1 * p.lc1**2 + p.m2 * (p.l1**2 + p.lc2**2) + p.I1 + p.I2,
        p.m2 * p.l1 * p.lc2,
        p.m2 * p.lc2**2 + p.I2,
        p.m1 * p.lc1 + p.m2 * p.l1,
        p.m2 * p.lc2,
    )


def mass_matrix(th: Theta, q: Vec2) -> Mat2:
    """Inertia matrix M(q) (kg m^2), symmetric positive definite, shape (2, 2)."""
    c2 = math.cos(q[1])
    m11 = th[0] + 2.0 * th[1] * c2
    m12 = th[2] + th[1] * c2
    return ((m11, m12), (m12, th[2]))


def coriolis_matrix(th: Theta, q: Vec2, dq: Vec2) -> Mat2:
    """Coriolis/centrifugal matrix C(q, q') (kg m^2 / s), chosen so that M' - 2C is skew."""
    h = th[1] * math.sin(q[1])
    return ((-h * dq[1], -h * (dq[0] + dq[1])), (h * dq[0], 0.0))


def gravity_torque(th: Theta, q: Vec2, gravity: float = GRAVITY) -> Vec2:
    """Gravity torque g(q) (N m): g = [T4 g cos q1 + T5 g cos(q1+q2), T5 g cos(q1+q2)]."""
    c12 = math.cos(q[0] + q[1])
    return (th[3] * gravity * math.cos(q[0]) + th[4] * gravity * c12, th[4] * gravity * c12)


def regressor(q: Vec2, dq: Vec2, xi: Vec2, dxi: Vec2, gravity: float = GRAVITY) -> Regressor:
    """Y(q, q', xi, xi') (2 x 5) with Y Theta = M(q) xi' + C(q, q') xi + g(q).

    Args:
        q, dq: joint positions (rad) and velocities (rad/s).
        xi, dxi: a reference velocity (rad/s) and its derivative (rad/s^2).
    """
    c2, s2 = math.cos(q[1]), math.sin(q[1])
    gc1 = gravity * math.cos(q[0])
    gc12 = gravity * math.cos(q[0] + q[1])
    row1 = (
        dxi[0],
        c2 * (2.0 * dxi[0] + dxi[1]) - s2 * (dq[1] * xi[0] + (dq[0] + dq[1]) * xi[1]),
        dxi[1],
        gc1,
        gc12,
    )
    row2 = (0.0, c2 * dxi[0] + s2 * dq[0] * xi[0], dxi[0] + dxi[1], 0.0, gc12)
    return (row1, row2)


def regressor_times(y: Regressor, th: Theta) -> Vec2:
    """Y Theta (N m), shape (2,)."""
    r1, r2 = y
    return (
        r1[0] * th[0] + r1[1] * th[1] + r1[2] * th[2] + r1[3] * th[3] + r1[4] * th[4],
        r2[0] * th[0] + r2[1] * th[1] + r2[2] * th[2] + r2[3] * th[3] + r2[4] * th[4],
    )


def regressor_transpose_times(y: Regressor, s: Vec2) -> Theta:
    """Y^T s, shape (5,)."""
    r1, r2 = y
    return (
        r1[0] * s[0] + r2[0] * s[1],
        r1[1] * s[0] + r2[1] * s[1],
        r1[2] * s[0] + r2[2] * s[1],
        r1[3] * s[0] + r2[3] * s[1],
        r1[4] * s[0] + r2[4] * s[1],
    )


def forward_dynamics(p: ArmParams, q: Vec2, dq: Vec2, tau: Vec2) -> Vec2:
    """Joint accelerations q'' = M^-1 (tau - C q' - g) (rad/s^2) for net joint torque tau (N m)."""
    th = p.theta
    (m11, m12), (_, m22) = mass_matrix(th, q)
    (c11, c12), (c21, _) = coriolis_matrix(th, q, dq)
    g1, g2 = gravity_torque(th, q, p.gravity)
    b1 = tau[0] - c11 * dq[0] - c12 * dq[1] - g1
    b2 = tau[1] - c21 * dq[0] - g2
    det = m11 * m22 - m12 * m12
    return ((m22 * b1 - m12 * b2) / det, (m11 * b2 - m12 * b1) / det)


def integrate(p: ArmParams, q: Vec2, dq: Vec2, tau: Vec2, dt: float) -> tuple[Vec2, Vec2]:
    """One semi-implicit (symplectic) Euler step of length dt (s): velocity first, then position."""
    a1, a2 = forward_dynamics(p, q, dq, tau)
    v1, v2 = dq[0] + dt * a1, dq[1] + dt * a2
    return (q[0] + dt * v1, q[1] + dt * v2), (v1, v2)


def integrate_rk4(p: ArmParams, q: Vec2, dq: Vec2, tau: Vec2, dt: float) -> tuple[Vec2, Vec2]:
    """One classical Runge-Kutta step (torque held constant over the step); for reference runs."""

    def f(qq: Vec2, vv: Vec2) -> tuple[Vec2, Vec2]:
        return vv, forward_dynamics(p, qq, vv, tau)

    def add(a: Vec2, b: Vec2, h: float) -> Vec2:
        return (a[0] + h * b[0], a[1] + h * b[1])

    k1q, k1v = f(q, dq)
    k2q, k2v = f(add(q, k1q, dt / 2), add(dq, k1v, dt / 2))
    k3q, k3v = f(add(q, k2q, dt / 2), add(dq, k2v, dt / 2))
    k4q, k4v = f(add(q, k3q, dt), add(dq, k3v, dt))
    qn = tuple(q[i] + dt / 6 * (k1q[i] + 2 * k2q[i] + 2 * k3q[i] + k4q[i]) for i in range(2))
    vn = tuple(dq[i] + dt / 6 * (k1v[i] + 2 * k2v[i] + 2 * k3v[i] + k4v[i]) for i in range(2))
    return (qn[0], qn[1]), (vn[0], vn[1])


def energy(p: ArmParams, q: Vec2, dq: Vec2) -> float:
    """Total mechanical energy (J): 1/2 q'^T M q' + T4 g sin q1 + T5 g sin(q1 + q2)."""
    th = p.theta
    (m11, m12), (_, m22) = mass_matrix(th, q)
    kinetic = 0.5 * (m11 * dq[0] ** 2 + 2.0 * m12 * dq[0] * dq[1] + m22 * dq[1] ** 2)
    potential = p.gravity * (th[3] * math.sin(q[0]) + th[4] * math.sin(q[0] + q[1]))
    return kinetic + potential


def forward_kinematics(p: ArmParams, q: Vec2) -> tuple[Vec2, Vec2]:
    """Elbow and end-effector positions (m) in the base frame: ((x1, y1), (x2, y2))."""
    x1, y1 = p.l1 * math.cos(q[0]), p.l1 * math.sin(q[0])
    a12 = q[0] + q[1]
    return (x1, y1), (x1 + p.l2 * math.cos(a12), y1 + p.l2 * math.sin(a12))


def jacobian(p: ArmParams, q: Vec2) -> Mat2:
    """End-effector Jacobian J(q) (m/rad): [x', y'] = J q'."""
    s1, c1 = math.sin(q[0]), math.cos(q[0])
    s12, c12 = math.sin(q[0] + q[1]), math.cos(q[0] + q[1])
    return (
        (-p.l1 * s1 - p.l2 * s12, -p.l2 * s12),
        (p.l1 * c1 + p.l2 * c12, p.l2 * c12),
    )


def joint_torque_from_force(p: ArmParams, q: Vec2, force: Vec2) -> Vec2:
    """J(q)^T F (N m): joint torque produced by a force F (N, world frame) at the end effector."""
    (j11, j12), (j21, j22) = jacobian(p, q)
    return (j11 * force[0] + j21 * force[1], j12 * force[0] + j22 * force[1])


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


class _LawProtocol:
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


def arm_params(model: ChainModel) -> ArmParams:
    """The ArmParams of a 2-link chain."""
    assert model.n == 2
    (l1, l2), (m1, m2), (c1, c2), (i1, i2) = model.length, model.mass, model.com, model.inertia
    return ArmParams(m1, m2, i1, i2, l1, l2, c1, c2, model.gravity)


LOCAL_ARM = ArmParams.uniform_links(m=(1.4, 1.0), inertia=(0.22, 0.24), length=(0.6, 0.4))
REMOTE_ARM = ArmParams.uniform_links(m=(1.8, 1.6), inertia=(0.35, 0.33), length=(0.8, 0.6))


def chain_model(p: ArmParams) -> ChainModel:
    """The chain of an ArmParams (no friction)."""
    return ChainModel(
        length=(p.l1, p.l2), mass=(p.m1, p.m2), com=(p.lc1, p.lc2), inertia=(p.I1, p.I2), gravity=p.gravity
    )


LOCAL_THETA_NOMINAL: Theta = (0.56, 0.23, 0.19, 0.97, 0.18)
REMOTE_THETA_NOMINAL: Theta = (1.63, 0.42, 0.44, 1.95, 0.5)
