"""A planar serial chain of n links: the arm model of both stations (the paper's 2-DoF arms are n = 2).

Pinocchio's split: a frozen :class:`ChainModel` says what the chain is (link lengths, masses,
centres of mass, inertias, joint friction, gravity); the functions below are pure maths on
numpy float64 arrays and hold no state (the tick runs the same maths compiled, :mod:`teleop.shared.model.kernel`):

* Vertical plane, x horizontal, y up, base at the origin, gravity ``-gravity`` along y.
* ``q_1`` is the angle of link 1 from the horizontal, ``q_i`` (i > 1) the angle of link i
  relative to link i-1 (rad). The absolute link angles are ``phi = S q`` with ``S`` the
  lower-triangular matrix of ones (``phi_i = q_1 + ... + q_i``); joint rates map the same way.
* Model: ``M(q) q'' + C(q, q') q' + g(q) + F q' = tau`` (``F = diag(friction)``, viscous joint
  friction, not part of Theta: the laws' disturbance terms see it as a disturbance).

Derivation (docs/PAPER.md, "n joints"). In absolute angles the kinetic energy is
``1/2 phi'^T D(phi) phi'`` with ``D_ii = J_i`` and ``D_ij = b_ij cos(phi_i - phi_j)`` (i != j),

* ``J_i = I_i + m_i lc_i^2 + l_i^2 (m_{i+1} + ... + m_n)``: link i about its proximal joint with
  the links beyond it lumped at its tip (kg m^2);
* ``a_i = m_i lc_i + l_i (m_{i+1} + ... + m_n)``: first moment of links i..n along link i (kg m);
* ``b_ij = l_i a_j`` for i < j (kg m^2), ``b_ji = b_ij``;

and the potential is ``gravity * sum_i a_i sin(phi_i)``. So ``M = S^T D S``, ``C = S^T C_abs S``
with ``C_abs_ij = b_ij sin(phi_i - phi_j) phi_j'`` (zero diagonal; ``D' - 2 C_abs`` and hence
``M' - 2 C`` are skew-symmetric) and ``g = S^T (gravity a_i cos(phi_i))_i``.

**Theta** (p = n (n + 3) / 2 entries): the upper triangle of the inertia table row by row, then
the first moments::

    [K_1, b_12, ..., b_1n,  K_2, b_23, ..., b_2n,  ...,  K_n,  a_1, ..., a_n]

with ``K_i = J_i + J_{i+1} + ... + J_n``. The ``b_ij`` are separate entries (not ``l_i a_j``):
a controller's nominal Theta need not be physically consistent, as the paper's are not.
For n = 2 this is exactly the paper's ``[T1, T2, T3, T4, T5]`` of section 3.1 (``T1 = J1 + J2``,
``T2 = m2 l1 lc2 = b_12``, ``T3 = J2``, ``T4 = a_1``, ``T5 = a_2``): the linear map from the
paper's vector to this one is the identity (:func:`theta_from_paper`), and :func:`regressor`
equals the paper's closed-form 2 x 5 regressor column by column (tests/reference_2dof.py).

**Regressor**: ``Y(q, q', xi, xi') Theta = M(q) xi' + C(q, q') xi + g(q)``, ``Y = S^T R`` where
R (the regressor in absolute angles, rows = links) has at most two non-zeros per column.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

GRAVITY = 9.8  # m/s^2, the paper's value

__all__ = [
    "GRAVITY",
    "ChainModel",
    "JointVec",
    "absolute",
    "coriolis_matrix",
    "end_effector",
    "energy",
    "forward_dynamics",
    "forward_kinematics",
    "gravity_torque",
    "integrate",
    "integrate_rk4",
    "jacobian",
    "joint_torque_from_force",
    "mass_matrix",
    "n_params",
    "regressor",
    "theta_from_paper",
    "theta_layout",
    "theta_parts",
]


JointVec = tuple[float, ...]
"""A joint vector (rad, rad/s or N m), one float per joint: plain tuples on the station's tick
(cheaper than small numpy arrays there; the kernel gets them packed into float64 arrays)."""


def n_params(n: int) -> int:
    """Length p of Theta for n joints: n (n + 1) / 2 inertia entries plus n first moments."""
    return n * (n + 3) // 2


def theta_layout(n: int) -> list[str]:
    """Names of Theta's entries in order: ``K1, b12, ..., b1n, K2, ..., Kn, a1, ..., an``."""
    names: list[str] = []
    for i in range(1, n + 1):
        names.append(f"K{i}")
        names.extend(f"b{i}{j}" if n < 10 else f"b{i}_{j}" for j in range(i + 1, n + 1))
    names.extend(f"a{i}" for i in range(1, n + 1))
    return names


def _check_n(theta: np.ndarray, n: int) -> None:
    if theta.shape != (n_params(n),):
        raise ValueError(f"Theta for {n} joints must have shape ({n_params(n)},), got {theta.shape}")


def theta_parts(theta: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unpack Theta (p,) into ``J`` (n,), the symmetric ``b`` table (n, n, zero diagonal), ``a`` (n,)."""
    theta = np.asarray(theta, dtype=np.float64)
    _check_n(theta, n)
    k = np.empty(n)
    b = np.zeros((n, n))
    c = 0
    for i in range(n):
        k[i] = theta[c]
        c += 1
        for j in range(i + 1, n):
            b[i, j] = b[j, i] = theta[c]
            c += 1
    j_link = k - np.append(k[1:], 0.0)  # J_i = K_i - K_{i+1}
    return j_link, b, theta[c:].copy()


def theta_from_paper(theta5: tuple[float, float, float, float, float] | np.ndarray) -> np.ndarray:
    """The paper's 2-DoF ``[T1, ..., T5]`` (section 3.1) as the chain's Theta for n = 2.

    The map is the identity: the chain's layout ``[K1, b12, K2, a1, a2]`` is the paper's
    ``[T1, T2, T3, T4, T5]`` entry by entry (module docstring), so a nominal vector the paper
    prints is used unchanged.
    """
    out = np.array(theta5, dtype=np.float64)
    _check_n(out, 2)
    return out


@dataclass(frozen=True, slots=True)
class ChainModel:
    """Physical parameters of an n-link planar chain (the truth a simulator integrates).

    Attributes (one entry per link, base to tip; tuples of floats):
        length: link lengths l_i (m, > 0).
        mass: link masses m_i (kg, > 0).
        com: distance lc_i from joint i to the link's centre of mass along the link (m, in [0, l_i]).
        inertia: link inertias I_i about their centres of mass (kg m^2, > 0).
        friction: viscous joint friction f_i (N m s/rad, >= 0); empty means none.
        gravity: gravitational acceleration (m/s^2, >= 0), acting along -y.
        theta: the true Theta (p,), derived at construction (read-only array).
    """

    length: tuple[float, ...]
    mass: tuple[float, ...]
    com: tuple[float, ...]
    inertia: tuple[float, ...]
    friction: tuple[float, ...] = ()
    gravity: float = GRAVITY
    theta: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        n = len(self.length)
        if n < 1:
            raise ValueError("ChainModel needs at least one link")
        friction = self.friction if self.friction else (0.0,) * n
        for name, values in (("mass", self.mass), ("com", self.com), ("inertia", self.inertia), ("friction", friction)):
            if len(values) != n:
                raise ValueError(f"ChainModel.{name} must have {n} entries (one per link), got {len(values)}")
        fields = {
            "length": tuple(float(v) for v in self.length),
            "mass": tuple(float(v) for v in self.mass),
            "com": tuple(float(v) for v in self.com),
            "inertia": tuple(float(v) for v in self.inertia),
            "friction": tuple(float(v) for v in friction),
        }
        for name in ("length", "mass", "inertia"):
            for i, v in enumerate(fields[name]):
                if not (math.isfinite(v) and v > 0.0):
                    raise ValueError(f"ChainModel.{name}[{i}] must be finite and > 0, got {v}")
        for i, (v, l) in enumerate(zip(fields["com"], fields["length"], strict=True)):
            if not (math.isfinite(v) and 0.0 <= v <= l):
                raise ValueError(f"ChainModel.com[{i}] must lie in [0, length[{i}]], got {v}")
        for i, v in enumerate(fields["friction"]):
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"ChainModel.friction[{i}] must be finite and >= 0, got {v}")
        if not (math.isfinite(self.gravity) and self.gravity >= 0.0):
            raise ValueError(f"ChainModel.gravity must be finite and >= 0, got {self.gravity}")
        for name, value in fields.items():
            object.__setattr__(self, name, value)
        object.__setattr__(self, "gravity", float(self.gravity))
        theta = _theta_from_physical(fields["length"], fields["mass"], fields["com"], fields["inertia"])
        theta.flags.writeable = False
        object.__setattr__(self, "theta", theta)

    @property
    def n(self) -> int:
        """Number of joints (= links)."""
        return len(self.length)

    @property
    def lengths(self) -> tuple[float, ...]:
        """Link lengths l_i (m), base to tip: what a drawing of the arm needs."""
        return self.length

    @property
    def reach(self) -> float:
        """Largest distance of the end effector from the base (m)."""
        return float(sum(self.length))

    @classmethod
    def uniform_links(
        cls,
        *,
        length: tuple[float, ...],
        mass: tuple[float, ...],
        inertia: tuple[float, ...],
        friction: tuple[float, ...] = (),
        gravity: float = GRAVITY,
    ) -> ChainModel:
        """Chain whose centres of mass sit at mid-link (the paper's assumption, lc = l / 2)."""
        com = tuple(l / 2.0 for l in length)
        return cls(length=length, mass=mass, com=com, inertia=inertia, friction=friction, gravity=gravity)


def _theta_from_physical(
    length: tuple[float, ...], mass: tuple[float, ...], com: tuple[float, ...], inertia: tuple[float, ...]
) -> np.ndarray:
    n = len(length)
    beyond = [sum(mass[i + 1 :]) for i in range(n)]  # mass of the links beyond link i (kg)
    j_link = [inertia[i] + mass[i] * com[i] ** 2 + length[i] ** 2 * beyond[i] for i in range(n)]
    a = [mass[i] * com[i] + length[i] * beyond[i] for i in range(n)]
    out: list[float] = []
    for i in range(n):
        out.append(sum(j_link[i:]))
        out.extend(length[i] * a[j] for j in range(i + 1, n))
    out.extend(a)
    return np.array(out, dtype=np.float64)


def absolute(x: np.ndarray) -> np.ndarray:
    """S x: joint angles (or rates) to absolute link angles (or rates), shape (n,) -> (n,)."""
    return np.cumsum(np.asarray(x, dtype=np.float64))


def _suffix(r: np.ndarray) -> np.ndarray:
    """S^T r along the first axis: row k is the sum of rows k..n-1."""
    return np.cumsum(r[::-1], axis=0)[::-1]


def _s_matrix(n: int) -> np.ndarray:
    return np.tril(np.ones((n, n)))


def _diff(phi: np.ndarray) -> np.ndarray:
    """phi_i - phi_j, shape (n, n)."""
    return phi[:, None] - phi[None, :]


def mass_matrix(theta: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Inertia matrix M(q) = S^T D(phi) S (kg m^2), symmetric positive definite, shape (n, n).

    Args:
        theta: Theta (p,), true or nominal.
        q: joint positions (rad), shape (n,).
    """
    q = np.asarray(q, dtype=np.float64)
    n = q.shape[0]
    j_link, b, _ = theta_parts(theta, n)
    d = b * np.cos(_diff(absolute(q))) + np.diag(j_link)
    s = _s_matrix(n)
    m = s.T @ d @ s
    return 0.5 * (m + m.T)  # exactly symmetric (the products round the two triangles differently)


def coriolis_matrix(theta: np.ndarray, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """Coriolis/centrifugal matrix C(q, q') = S^T C_abs S (kg m^2 / s), shape (n, n); M' - 2C is skew."""
    q = np.asarray(q, dtype=np.float64)
    n = q.shape[0]
    _, b, _ = theta_parts(theta, n)
    c_abs = b * np.sin(_diff(absolute(q))) * absolute(dq)[None, :]
    s = _s_matrix(n)
    return s.T @ c_abs @ s


def gravity_torque(theta: np.ndarray, q: np.ndarray, gravity: float = GRAVITY) -> np.ndarray:
    """Gravity torque g(q) = S^T (gravity a_i cos phi_i) (N m), shape (n,)."""
    q = np.asarray(q, dtype=np.float64)
    _, _, a = theta_parts(theta, q.shape[0])
    return _suffix(gravity * a * np.cos(absolute(q)))


def regressor(q: np.ndarray, dq: np.ndarray, xi: np.ndarray, dxi: np.ndarray, gravity: float = GRAVITY) -> np.ndarray:
    """Y(q, q', xi, xi') (n, p) with Y Theta = M(q) xi' + C(q, q') xi + g(q), for every Theta.

    Args:
        q, dq: joint positions (rad) and velocities (rad/s), shape (n,).
        xi, dxi: a reference velocity (rad/s) and its derivative (rad/s^2), shape (n,).
        gravity: m/s^2.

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


def forward_kinematics(model: ChainModel, q: np.ndarray) -> np.ndarray:
    """Joint positions (m) in the base frame, shape (n + 1, 2): row 0 the base, row n the end effector."""
    phi = absolute(q)
    lengths = np.asarray(model.length)
    out = np.zeros((len(lengths) + 1, 2))
    out[1:, 0] = np.cumsum(lengths * np.cos(phi))
    out[1:, 1] = np.cumsum(lengths * np.sin(phi))
    return out


def end_effector(model: ChainModel, q: np.ndarray) -> np.ndarray:
    """End-effector (tip of link n) position (m), shape (2,)."""
    return forward_kinematics(model, q)[-1]


def jacobian(model: ChainModel, q: np.ndarray) -> np.ndarray:
    """End-effector Jacobian J(q) (m/rad), shape (2, n): [x', y'] = J q'.

    Column k sums the tip motions of links k..n: ``J[:, k] = sum_{i >= k} l_i (-sin phi_i, cos phi_i)``.
    """
    phi = absolute(q)
    lengths = np.asarray(model.length)
    return np.stack([_suffix(-lengths * np.sin(phi)), _suffix(lengths * np.cos(phi))])


def joint_torque_from_force(model: ChainModel, q: np.ndarray, force: np.ndarray) -> np.ndarray:
    """J(q)^T F (N m), shape (n,): joint torque produced by a force F (N, world frame, (2,)) at the end effector."""
    return jacobian(model, q).T @ np.asarray(force, dtype=np.float64)
