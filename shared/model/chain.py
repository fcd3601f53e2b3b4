"""A planar serial chain of n links: the arm model of both stations (the paper's 2-DoF arms are n = 2).

A frozen :class:`ChainModel` says what the chain is; the functions below are pure numpy maths on
float64 arrays (the tick runs the dynamics compiled, :mod:`teleop.shared.model.kernel`; the dense
reference the tests check it against is tests/reference_chain.py). Vertical plane, x horizontal,
y up, gravity ``-gravity`` along y; ``q_1`` from the horizontal, ``q_i`` relative to link i-1
(rad), absolute link angles ``phi = S q`` (S lower-triangular ones). The model ``M q'' + C q' + g
+ F q' = tau``, its derivation and Theta's layout (p = n (n + 3) / 2 entries, ``[K_1, b_12, ...,
b_1n, K_2, ..., K_n, a_1, ..., a_n]``, for n = 2 the paper's ``[T1, ..., T5]``): docs/PAPER.md,
"n joints".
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
    "forward_kinematics",
    "gravity_torque",
    "jacobian",
    "joint_torque_from_force",
    "mass_matrix",
    "n_params",
    "theta_parts",
]


JointVec = tuple[float, ...]
"""A joint vector (rad, rad/s or N m), one float per joint: plain tuples on the station's tick
(cheaper than small numpy arrays there; the kernel gets them packed into float64 arrays)."""


def n_params(n: int) -> int:
    """Length p of Theta for n joints: n (n + 1) / 2 inertia entries plus n first moments."""
    return n * (n + 3) // 2


def theta_parts(theta: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unpack Theta (p,) into ``J`` (n,), the symmetric ``b`` table (n, n, zero diagonal), ``a`` (n,)."""
    theta = np.asarray(theta, dtype=np.float64)
    if theta.shape != (n_params(n),):
        raise ValueError(f"Theta for {n} joints must have shape ({n_params(n)},), got {theta.shape}")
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
        raw = {"length": self.length, "mass": self.mass, "com": self.com, "inertia": self.inertia, "friction": friction}
        for name, values in raw.items():
            if len(values) != n:
                raise ValueError(f"ChainModel.{name} must have {n} entries (one per link), got {len(values)}")
        fields = {name: tuple(float(v) for v in values) for name, values in raw.items()}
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


def gravity_torque(theta: np.ndarray, q: np.ndarray, gravity: float = GRAVITY) -> np.ndarray:
    """Gravity torque g(q) = S^T (gravity a_i cos phi_i) (N m), shape (n,)."""
    q = np.asarray(q, dtype=np.float64)
    _, _, a = theta_parts(theta, q.shape[0])
    return _suffix(gravity * a * np.cos(absolute(q)))


def forward_kinematics(model: ChainModel, q: np.ndarray) -> np.ndarray:
    """Joint positions (m) in the base frame, shape (n + 1, 2): row 0 the base, row n the end effector."""
    phi = absolute(q)
    lengths = np.asarray(model.length)
    out = np.zeros((len(lengths) + 1, 2))
    out[1:, 0] = np.cumsum(lengths * np.cos(phi))
    out[1:, 1] = np.cumsum(lengths * np.sin(phi))
    return out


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
