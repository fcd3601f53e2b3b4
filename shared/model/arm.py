"""The 2-DoF planar arm of the paper (Dao, Nguyen, Liu 2021, section 3.1): Euler-Lagrange model.

Conventions (see ``docs/PAPER.md``, eq. 1):

* Vertical plane, x horizontal, y up, base at the origin; gravity ``-gravity`` along y.
* ``q1`` is the angle of link 1 from the horizontal (rad), ``q2`` the angle of link 2
  relative to link 1 (rad). Joint vectors are plain ``(float, float)`` tuples: for two joints
  plain floats are 5-25x faster than numpy (see ``docs/FACTS.md``).
* Model: ``M(q) q'' + C(q, q') q' + g(q) = tau`` with the parameter vector
  ``Theta = [T1, T2, T3, T4, T5]`` (kg m^2, kg m^2, kg m^2, kg m, kg m) so that
  ``M xi' + C xi + g = Y(q, q', xi, xi') Theta`` (linear in the parameters).

Everything here is pure: functions of parameters and state, no I/O, no mutable globals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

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


# The paper's two arms (section 3.1) and the nominal vectors its controllers believe.
LOCAL_ARM = ArmParams.uniform_links(m=(1.4, 1.0), inertia=(0.22, 0.24), length=(0.6, 0.4))
REMOTE_ARM = ArmParams.uniform_links(m=(1.8, 1.6), inertia=(0.35, 0.33), length=(0.8, 0.6))
LOCAL_THETA_PRINTED: Theta = (0.99, 0.12, 0.28, 1.02, 0.20)
REMOTE_THETA_PRINTED: Theta = (2.14, 0.38, 0.47, 2.0, 0.48)
LOCAL_THETA_NOMINAL: Theta = (0.56, 0.23, 0.19, 0.97, 0.18)
REMOTE_THETA_NOMINAL: Theta = (1.63, 0.42, 0.44, 1.95, 0.5)

ARM_PRESETS: dict[str, ArmParams] = {"paper_local": LOCAL_ARM, "paper_remote": REMOTE_ARM}
THETA_NOMINAL_PRESETS: dict[str, Theta] = {
    "paper_local": LOCAL_THETA_NOMINAL,
    "paper_remote": REMOTE_THETA_NOMINAL,
}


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
