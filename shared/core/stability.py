"""What the paper's theorems promise for a scenario (docs/PAPER.md, "Stability conditions"). Pure.

:func:`delay_bounds` (T_bar_i and T_dil, the bound on the delay's **negative rate**: the paper
assumes ``-T_dil <= T_i'(t) < 1``), :func:`law2_conditions` (eqs. 44-45), :func:`pdd_condition`,
:func:`lemma3_bound` (Law 1's finite-time bound) and :func:`stability_report`, the ``stability``
section of ``meta.json``. ``T_l`` is the delay of what the local side sends (``channel.local_to_remote``).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from teleop.shared.model.chain import ChainModel, JointVec, mass_matrix
from teleop.shared.model.laws import DelayedFiniteTimeLaw, FiniteTimeLaw, PDdLaw, regularised_power
from teleop.shared.protocol.channel import channel_from_config
from teleop.shared.protocol.delay import ConstantDelay, DelayProfile, SinusoidDelay

UPSILON = 0.5
"""Lemma 3's free constant 0 < upsilon < 1 (**choice**): it trades the time bound (1 / upsilon)
against the size of the neighbourhood reached (1 / (1 - upsilon)); 0.5 balances them."""


SAMPLED_SPAN_S = 600.0
"""Longest span (s) a non-analytic delay profile is sampled over (a soak's hour would be 3.6 M draws)."""


@dataclass(frozen=True, slots=True)
class DelayBounds:
    """What the theorems need of one delay profile: ``bound`` T_bar_i (s), ``t_dil`` T_dil >= -T_i' and
    ``max_rate`` >= T_i' (s/s; the paper needs T_i' < 1: no overtaking), ``method`` ``"analytic"`` or
    ``"sampled"``."""

    bound: float
    t_dil: float
    max_rate: float
    method: str

    @property
    def t_dil_receiver(self) -> float:
        """T_dil of the delay as the receiver sees it (s/s): the channel applies d at send time, so
        T(t) = d(t_s) with t = t_s + d(t_s) has T' = d' / (1 + d'), bounded by t_dil / (1 - t_dil)."""
        return self.t_dil / (1.0 - self.t_dil) if self.t_dil < 1.0 else math.inf

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (an unbounded figure is None)."""
        receiver = self.t_dil_receiver if math.isfinite(self.t_dil_receiver) else None
        return {"T_bar_s": self.bound, "T_dil": self.t_dil, "T_dil_receiver_time": receiver,
                "max_rate": self.max_rate, "method": self.method}  # fmt: skip


def delay_bounds(profile: DelayProfile, *, duration: float, dt: float, seed: int = 0) -> DelayBounds:
    """Bounds of ``profile`` over [0, duration]: analytic for a constant and for a sinusoid (bound
    ``offset + sum |a_k|``, rate ``sum |a_k w_k|``), else sampled every ``dt`` (over at most
    ``SAMPLED_SPAN_S``) with a seeded generator (a jitter redrawn per message has a rate ~ spread / dt).
    """
    if isinstance(profile, ConstantDelay):
        return DelayBounds(profile.seconds, 0.0, 0.0, "analytic")
    if isinstance(profile, SinusoidDelay):
        rate = sum(abs(a * w) for a, w, _ in profile.terms)
        return DelayBounds(max(0.0, profile.offset + sum(abs(a) for a, _, _ in profile.terms)), rate, rate, "analytic")
    rng = random.Random(seed)
    n = max(2, int(round(min(duration, SAMPLED_SPAN_S) / dt)) + 1)
    values = [profile.delay(k * dt, rng) for k in range(n)]
    rates = [(b - a) / dt for a, b in zip(values, values[1:], strict=False)]
    return DelayBounds(max(values), max(0.0, -min(rates)), max(rates), "sampled")


def law2_conditions(law: DelayedFiniteTimeLaw, local: DelayBounds, remote: DelayBounds) -> dict[str, Any]:
    """Conditions (44)-(45) of Theorem 2, per side: kappa_i = k_t - k_d T_dil,i / 2 > lambda k_t T_bar
    (``local``: the bounds of T_l, ``remote`` of T_r), with ``margin`` kappa - bound (N m s/rad) and
    ``ratio`` bound / kappa. Sufficient, not necessary."""
    t_bar = local.bound + remote.bound
    bound = law.lam * law.k_t * t_bar
    out: dict[str, Any] = {}
    for side, b in (("local", local), ("remote", remote)):
        kappa = law.k_t - law.k_d * b.t_dil / 2.0
        out[side] = {
            "T_dil": b.t_dil,
            "T_bar": t_bar,
            "kappa": kappa,
            "bound": bound,
            "margin": kappa - bound,
            "ratio": bound / kappa if kappa > 0 else None,  # None: kappa <= 0, no gain can meet it
            "holds": kappa > bound and b.max_rate < 1.0,
        }
    out["holds"] = out["local"]["holds"] and out["remote"]["holds"]
    return out


def pdd_condition(law: PDdLaw, local: DelayBounds, remote: DelayBounds) -> dict[str, Any]:
    """PD+d's delay-robustness condition 4 b_l b_r > (T_bar_l^2 + T_bar_r^2) k_p^2 (Nuno et al.)."""
    lhs = 4.0 * law.b * law.b
    rhs = (local.bound**2 + remote.bound**2) * law.k_p**2
    return {"lhs": lhs, "rhs": rhs, "holds": lhs > rhs}


def max_inertia_eigenvalue(arm: ChainModel, samples: int = 721) -> float:
    """lambda_max of the arm's M(q) over all configurations (kg m^2). M depends on q_2..q_n only: for two
    joints q_2 is sampled over a turn (``samples`` points); for more, ``samples`` x (n - 1) seeded
    random configurations and the stretched-out one (q = 0, where the inertia peaks for a chain)."""
    th, n = np.asarray(arm.theta, dtype=np.float64), arm.n
    if n == 1:
        return float(th[0])
    if n == 2:
        configs = [np.array([0.0, 2.0 * math.pi * k / (samples - 1)]) for k in range(samples)]
    else:
        rng = np.random.default_rng(0)
        configs = [np.zeros(n)] + [rng.uniform(-math.pi, math.pi, n) for _ in range(samples * (n - 1))]
    return max(float(np.linalg.eigvalsh(mass_matrix(th, q))[-1]) for q in configs)


def lemma3_time(v0: float, mu: float, exponent: float, upsilon: float = UPSILON) -> float:
    """Lemma 3: V' <= -mu V^a + delta reaches its neighbourhood within V(0)^(1-a) / (mu upsilon (1-a)) s."""
    return v0 ** (1.0 - exponent) / (mu * upsilon * (1.0 - exponent))


def lemma3_bound(
    law: FiniteTimeLaw,
    arms: tuple[ChainModel, ChainModel],
    q: tuple[JointVec, JointVec],
    dq: tuple[JointVec, JointVec],
    *,
    upsilon: float = UPSILON,
) -> dict[str, Any]:
    """Law 1's settling-time bound (s) from the state (q_l, q_r), (dq_l, dq_r) at which it engages.

    The proof of Theorem 1 in two stages (delay-free, tau_h = tau_e = 0), each bounded by Lemma 3:
    the sliding variables (eq. 29, V = sum s_i^T M_i s_i / 2, with Lemmas 4 and 5; ``c =
    2^((rho-1)/2)`` with the smoothing of :func:`teleop.shared.model.laws.smooth_signed_power`), then
    the coordination errors (eqs. 34-38, V_i = e_i^T e_i / 2; the printed eq. 38 has (1 - upsilon)
    for upsilon and lacks the (1 - sigma) / 2 factor). The bound is T_s + T_e (docs/PAPER.md).
    """
    (q_l, q_r), (dq_l, dq_r) = q, dq
    e_l = [b - a for a, b in zip(q_l, q_r, strict=True)]
    e_r = [-v for v in e_l]
    v_s = 0.0
    for arm, qi, dqi, ei in ((arms[0], q_l, dq_l, e_l), (arms[1], q_r, dq_r, e_r)):
        phi = [regularised_power(v, 0.0, law.sigma, law.e0)[0] for v in ei]
        s = np.array([v - law.lam * p for v, p in zip(dqi, phi, strict=True)])
        v_s += 0.5 * float(s @ mass_matrix(arm.theta, np.asarray(qi, dtype=np.float64)) @ s)
    lam_bar = max(max_inertia_eigenvalue(arms[0]), max_inertia_eigenvalue(arms[1]))
    rho_p = 0.5 * (1.0 + law.rho)
    c = 2.0 ** (0.5 * (law.rho - 1.0)) if law.s0 > 0.0 else 1.0
    mu_s = min(law.k_t, law.k_s * c) * (2.0 / lam_bar) ** rho_p
    t_s = lemma3_time(v_s, mu_s, rho_p, upsilon) if v_s > 0.0 else 0.0
    sig_p = 0.5 * (1.0 + law.sigma)
    mu_e = 2.0**sig_p * law.lam
    v_e = 0.5 * sum(v * v for v in e_l)  # the same on both sides when delay-free
    t_e = lemma3_time(v_e, mu_e, sig_p, upsilon) if v_e > 0.0 else 0.0
    return {
        "finite_time_bound_s": t_s + t_e,
        "sliding_stage_s": t_s,
        "error_stage_s": t_e,
        "V_s0": v_s,
        "V_e0": v_e,
        "lambda_bar_kg_m2": lam_bar,
        "mu_s": mu_s,
        "mu_e": mu_e,
        "upsilon": upsilon,
    }


def stability_report(scenario: Any) -> dict[str, Any]:
    """The ``stability`` section of a scenario (JSON-ready): the delay figures, (44)-(45) with the
    scenario's Law 2 gains (the paper's when it runs another law), PD+d's condition for PD+d. Law 1's
    bound needs the state at engagement: the simulator adds it (:func:`teleop.shared.core.metrics.settling`).
    """
    bounds = {}
    base_dir = str(Path(scenario.path).parent)
    for side, name in (("local", "local_to_remote"), ("remote", "remote_to_local")):
        profile: DelayProfile = ConstantDelay(0.0)
        if name in scenario.channel:
            line = channel_from_config(scenario.channel[name], f"channel.{name}", seed=scenario.seed, base_dir=base_dir)
            profile = line.profile
        bounds[side] = delay_bounds(profile, duration=scenario.duration, dt=scenario.dt, seed=scenario.seed)
    report: dict[str, Any] = {
        "law": scenario.law,
        "delays": {
            "T_l (local_to_remote)": bounds["local"].as_dict(),
            "T_r (remote_to_local)": bounds["remote"].as_dict(),
        },
    }
    law2 = scenario.make_law("local") if scenario.law == "law2" else DelayedFiniteTimeLaw(scenario.local.theta0)
    assert isinstance(law2, DelayedFiniteTimeLaw)
    report["law2_conditions"] = law2_conditions(law2, bounds["local"], bounds["remote"])
    if scenario.law != "law2":
        report["law2_conditions"]["note"] = "evaluated with the paper's Law 2 gains; this scenario runs " + scenario.law
    if scenario.law == "pdd":
        pdd = scenario.make_law("local")
        assert isinstance(pdd, PDdLaw)
        report["pdd_condition"] = pdd_condition(pdd, bounds["local"], bounds["remote"])
    if scenario.law == "law1":
        report["delay_free"] = bounds["local"].bound == 0.0 and bounds["remote"].bound == 0.0
    return report
