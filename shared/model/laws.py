"""The paper's control laws as frozen gains, evaluated by the compiled kernel (Dao, Nguyen, Liu 2021).

Every law maps the own joint state ``q, dq`` (rad, rad/s, shape (n,)), the coordination error
``e = q_peer(t - T(t)) - q`` (rad) and its derivative ``de`` (rad/s, the receiver's estimate:
:class:`teleop.shared.protocol.link.StreamDerivative`) to a joint torque (N m). The laws hold no
state (the robust terms of eqs. 18-19 are algebraic); each packs its gains once and a :meth:`step`
is one call of :mod:`teleop.shared.model.kernel`. The equations and the choices: docs/PAPER.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import numpy as np
from teleop.shared.model import kernel
from teleop.shared.model.chain import GRAVITY, JointVec

Theta = tuple[float, ...]

smooth_signed_power = kernel._smooth_signed_power
"""psi(x)^a smoothed inside |x| < x0: x (x^2 + x0^2)^((a - 1) / 2); x0 = 0 is the paper's term
(``s0`` of the gains, rad/s; docs/PAPER.md, "Smooth torques")."""

regularised_power = kernel._regularised_power
"""(phi, dphi): phi = psi(x)^a and its time derivative, continued linearly (the chord x0^(a-1) x)
inside |x| < x0 (``e0`` of the gains, rad; docs/PAPER.md, "Choices the paper leaves open")."""


def saturate(tau: JointVec, limit: JointVec | None) -> JointVec:
    """Clip each joint torque to [-limit_i, limit_i] (N m); ``None`` means no limit."""
    if limit is None:
        return tau
    return tuple([max(-lim, min(lim, v)) for v, lim in zip(tau, limit, strict=True)])


class LawOutput(NamedTuple):
    """What a law computed in one step (a NamedTuple: cheap to build on the tick).

    Attributes:
        tau: joint torque (N m), after saturation.
        s: sliding variable (rad/s); for PD+d the velocity is reported.
        saturated: True when the torque limit clipped any joint.
    """

    tau: JointVec
    s: JointVec
    saturated: bool


class Law(Protocol):
    """A control law: torque from own state and coordination error."""

    @property
    def name(self) -> str: ...

    def step(self, q: JointVec, dq: JointVec, e: JointVec, de: JointVec, w0: JointVec) -> LawOutput:
        """One evaluation; ``w0`` is the nominal disturbance w_i0(t) (N m)."""
        ...


class _Kernel:
    """A law's packed gains and its scratch arrays (owned by the thread that steps the law)."""

    __slots__ = ("gains", "n", "out", "x")

    def __init__(self, gains: np.ndarray) -> None:
        self.gains = gains
        self.n = n = int(gains[kernel.G_N])
        self.x = np.zeros(6 * n)
        self.out = np.zeros(2 * n + 1)

    def step(self, q: JointVec, dq: JointVec, e: JointVec, de: JointVec, w0: JointVec) -> LawOutput:
        n, x, out = self.n, self.x, self.out
        x[: 5 * n] = (*q, *dq, *e, *de, *w0)
        kernel.law_torque(self.gains, x, out)
        v = out.tolist()
        return LawOutput(tuple(v[:n]), tuple(v[n : 2 * n]), v[2 * n] != 0.0)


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
    torque_limit: JointVec | None = None
    gravity: float = GRAVITY
    name: str = "law1"

    packed: _Kernel = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        gains = kernel.pack_gains(
            kernel.LAW1, self.theta0, self.gravity, self.torque_limit, lam=self.lam, k_t=self.k_t,
            k_s=self.k_s, sigma=self.sigma, s_exp=self.rho, gamma=self.gamma, threshold=self.theta_threshold,
            d=self.d, eps=self.eps, e0=self.e0, s0=self.s0,
        )  # fmt: skip
        object.__setattr__(self, "packed", _Kernel(gains))

    def step(self, q: JointVec, dq: JointVec, e: JointVec, de: JointVec, w0: JointVec) -> LawOutput:
        """Torque of eq. 16 with the robust terms of eqs. 18-19 (N m)."""
        return self.packed.step(q, dq, e, de, w0)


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
    torque_limit: JointVec | None = None
    gravity: float = GRAVITY
    name: str = "law2"

    packed: _Kernel = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        gains = kernel.pack_gains(
            kernel.LAW2, self.theta0, self.gravity, self.torque_limit, lam=self.lam, k_t=self.k_t,
            k_s=self.k_s, k_d=self.k_d, s_exp=self.beta, gamma=self.gamma, threshold=self.theta_threshold, s0=self.s0,
        )  # fmt: skip
        object.__setattr__(self, "packed", _Kernel(gains))

    def step(self, q: JointVec, dq: JointVec, e: JointVec, de: JointVec, w0: JointVec) -> LawOutput:
        """Torque of eq. 41 (N m); ``w0`` is unused (Law 2 has no disturbance estimate)."""
        return self.packed.step(q, dq, e, de, w0)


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
    torque_limit: JointVec | None = None
    gravity: float = GRAVITY
    name: str = "pdd"

    packed: _Kernel = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        gains = kernel.pack_gains(kernel.PDD, self.theta0, self.gravity, self.torque_limit, k_p=self.k_p, b=self.b)
        object.__setattr__(self, "packed", _Kernel(gains))

    def step(self, q: JointVec, dq: JointVec, e: JointVec, de: JointVec, w0: JointVec) -> LawOutput:
        """Torque k_p e - b q' + g_hat(q) (N m); ``de`` and ``w0`` are unused."""
        return self.packed.step(q, dq, e, de, w0)


@dataclass(frozen=True, slots=True)
class HoldLaw:
    """Safe hold: nominal gravity compensation plus damping, no coupling: g_hat(q) - damping q' (N m).

    Attributes:
        theta0: nominal parameters (only the first moments a_i are used, for gravity).
        damping: N m s/rad.
        gravity: m/s^2.
    """

    theta0: Theta
    damping: float
    gravity: float = GRAVITY
    packed: _Kernel = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        gains = kernel.pack_gains(kernel.HOLD, self.theta0, self.gravity, None, damping=self.damping)
        object.__setattr__(self, "packed", _Kernel(gains))

    def torque(self, q: JointVec, dq: JointVec) -> JointVec:
        """The hold torque at (q, dq) (N m)."""
        zero = (0.0,) * self.packed.n  # the hold reads neither e, de nor w0
        return self.packed.step(q, dq, zero, zero, zero).tau


def law_gains(law: Law) -> np.ndarray:
    """The kernel's gains array of a law of this module (packed at its construction)."""
    packed = getattr(law, "packed", None)
    if not isinstance(packed, _Kernel):
        raise TypeError(f"{type(law).__name__} has no kernel form (laws of teleop.shared.model.laws have)")
    return packed.gains
