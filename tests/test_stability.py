"""The theorems' conditions and bounds against hand computations, and against the simulation."""

import math
import random
import tomllib

import pytest
from teleop.shared.core.metrics import settling
from teleop.shared.core.scenario import SCENARIO_DIR, load_scenario, parse_scenario
from teleop.shared.core.stability import delay_bounds, law2_conditions, lemma3_bound, stability_report
from teleop.shared.model.arm import LOCAL_ARM, REMOTE_ARM, REMOTE_THETA_NOMINAL
from teleop.shared.model.laws import DelayedFiniteTimeLaw, FiniteTimeLaw
from teleop.shared.protocol.delay import ConstantDelay, JitterDelay, SinusoidDelay
from teleop.tools.sim import simulate


class _Sampled:
    """A profile the analysis does not know, so it is sampled (here the paper's T_l)."""

    def delay(self, t: float, rng: random.Random) -> float:
        return SinusoidDelay.paper_T_l().delay(t, rng)

    def describe(self) -> dict:
        return {"kind": "test"}


def test_delay_bounds_of_the_papers_delays_by_hand():
    # T_l = 0.5 + 0.02 sin 3t + 0.03 sin 4t: T_bar = 0.55, -T_l' <= 0.02*3 + 0.03*4 = 0.18
    tl = delay_bounds(SinusoidDelay.paper_T_l(), duration=35.0, dt=0.001)
    assert (tl.bound, tl.t_dil, tl.method) == (pytest.approx(0.55), pytest.approx(0.18), "analytic")
    # T_r = 0.51 + 0.1 sin 2t: T_bar = 0.61, -T_r' <= 0.2
    tr = delay_bounds(SinusoidDelay.paper_T_r(), duration=35.0, dt=0.001)
    assert (tr.bound, tr.t_dil) == (pytest.approx(0.61), pytest.approx(0.2))
    # as the receiver sees them (delay applied at send time): T' = d' / (1 + d')
    assert tl.t_dil_receiver == pytest.approx(0.18 / 0.82) and tr.t_dil_receiver == pytest.approx(0.25)
    assert delay_bounds(ConstantDelay(0.2), duration=1.0, dt=0.001).t_dil == 0.0
    # sampled: the worst case the phases reach within 35 s (0.166), never above the analytic bound
    sampled = delay_bounds(_Sampled(), duration=35.0, dt=0.001)
    assert sampled.method == "sampled" and 0.16 < sampled.t_dil <= 0.18 and sampled.bound <= 0.55
    # a jitter redrawn per message has a rate of order spread / dt: T' < 1 fails
    jit = delay_bounds(JitterDelay(ConstantDelay(0.01), "uniform", 0.002), duration=2.0, dt=0.001)
    assert jit.max_rate > 1.0 and jit.t_dil > 1.0


def test_law2_conditions_for_the_papers_gains_and_delays_by_hand():
    law = DelayedFiniteTimeLaw(REMOTE_THETA_NOMINAL)  # k_t 15, k_d 5, lambda 3
    c = law2_conditions(
        law,
        delay_bounds(SinusoidDelay.paper_T_l(), duration=35, dt=1e-3),
        delay_bounds(SinusoidDelay.paper_T_r(), duration=35, dt=1e-3),
    )
    # kappa_l = 15 - 5 * 0.18 / 2 = 14.55, kappa_r = 15 - 5 * 0.2 / 2 = 14.5; lambda k_t T_bar = 3 * 15 * 1.16 = 52.2
    assert c["local"]["kappa"] == pytest.approx(14.55) and c["remote"]["kappa"] == pytest.approx(14.5)
    assert c["local"]["T_dil"] == pytest.approx(0.18) and c["remote"]["T_dil"] == pytest.approx(0.2)
    assert c["local"]["bound"] == pytest.approx(52.2) and c["local"]["T_bar"] == pytest.approx(1.16)
    assert c["local"]["margin"] == pytest.approx(14.55 - 52.2)
    assert c["remote"]["ratio"] == pytest.approx(3.6)  # the paper's own gains fail them by ~3.6x
    assert not c["local"]["holds"] and not c["remote"]["holds"] and not c["holds"]
    # small lambda and short delays meet them: kappa = 15 - 5 * 0.05 / 2 > 0.1 * 15 * 0.2
    short = SinusoidDelay(0.09, ((0.01, 5.0, 0.0),))
    ok = law2_conditions(DelayedFiniteTimeLaw(REMOTE_THETA_NOMINAL, lam=0.1), delay_bounds(short, duration=1, dt=1e-3),
                         delay_bounds(short, duration=1, dt=1e-3))  # fmt: skip
    assert ok["holds"] and ok["local"]["kappa"] == pytest.approx(14.875) and ok["local"]["bound"] == pytest.approx(0.3)


def test_stability_report_of_the_paper_scenarios():
    law2 = stability_report(load_scenario("paper-law2"))
    assert law2["law2_conditions"]["local"]["T_dil"] == pytest.approx(0.18) and not law2["law2_conditions"]["holds"]
    pdd = stability_report(load_scenario("paper-pdd"))
    assert pdd["pdd_condition"]["lhs"] == 1600.0 and pdd["pdd_condition"]["rhs"] == pytest.approx(
        (0.55**2 + 0.61**2) * 1600
    )
    law1 = stability_report(load_scenario("paper-law1"))
    assert law1["delay_free"] and law1["law2_conditions"]["holds"]  # no delay: kappa > 0 = bound


def test_lemma3_bound_by_hand():
    """The paper's initial state, Law 1's gains (lambda 2, k_t 20, k_s 40, sigma = rho = 0.5), upsilon 0.5."""
    law = FiniteTimeLaw(REMOTE_THETA_NOMINAL)
    q_l, q_r = (1.1, 0.9), (1.0, 1.2)
    b = lemma3_bound(law, (LOCAL_ARM, REMOTE_ARM), (q_l, q_r), ((0.0, 0.0), (0.0, 0.0)))
    # error stage: V_e = |e|^2 / 2 = (0.1^2 + 0.3^2) / 2 = 0.05; exponent (sigma + 1) / 2 = 0.75,
    # mu = 2^0.75 * lambda; T_e = V_e^0.25 / (mu * 0.5 * 0.25)
    t_e = 0.05**0.25 / (2**0.75 * 2.0 * 0.5 * 0.25)
    assert (
        b["V_e0"] == pytest.approx(0.05)
        and b["error_stage_s"] == pytest.approx(t_e)
        and t_e == pytest.approx(1.1247, abs=1e-4)
    )

    # sliding stage: s_i = -lambda psi(e_i)^0.5 at rest; V_s = sum s^T M s / 2 with the true M
    def quad(th, q, s):
        c = math.cos(q[1])
        m11, m12, m22 = th[0] + 2 * th[1] * c, th[2] + th[1] * c, th[2]
        return 0.5 * (m11 * s[0] ** 2 + 2 * m12 * s[0] * s[1] + m22 * s[1] ** 2)

    root = (math.sqrt(0.1), math.sqrt(0.3))
    s_l = (2.0 * root[0], -2.0 * root[1])  # e_l = [-0.1, 0.3]: s_l = -lambda [-0.316, 0.548]
    v_s = quad(LOCAL_ARM.theta, q_l, s_l) + quad(REMOTE_ARM.theta, q_r, (-s_l[0], -s_l[1]))
    assert b["V_s0"] == pytest.approx(v_s)
    # lambda_bar: largest eigenvalue of the remote M at cos q2 = 1: [[T1 + 2 T2, T3 + T2], [T3 + T2, T3]]
    th = REMOTE_ARM.theta
    a, off, d = th[0] + 2 * th[1], th[2] + th[1], th[2]
    lam_bar = 0.5 * (a + d) + math.sqrt(0.25 * (a - d) ** 2 + off**2)
    assert b["lambda_bar_kg_m2"] == pytest.approx(lam_bar, rel=1e-9)
    mu_s = min(20.0, 40.0 * 2**-0.25) * (2.0 / lam_bar) ** 0.75  # s0 > 0: c = 2^((rho - 1) / 2)
    assert b["sliding_stage_s"] == pytest.approx(v_s**0.25 / (mu_s * 0.5 * 0.25))
    assert b["finite_time_bound_s"] == pytest.approx(1.60, abs=0.01)


def _law1_from_history():
    doc = tomllib.loads((SCENARIO_DIR / "paper-law1.toml").read_text())
    doc["station"] = {"coupling": {"start": "history"}}
    return parse_scenario(doc, path=str(SCENARIO_DIR / "paper-law1.toml"))


@pytest.mark.parametrize("history", [False, True])
def test_lemma3_bound_holds_against_the_measured_settling(history):
    sc = _law1_from_history() if history else load_scenario("paper-law1")
    trace, _ = simulate(sc, duration=10.0)
    r = settling(trace, sc)
    assert r is not None and r["bound_holds"]
    assert r["engaged_at_s"] == (0.0 if history else pytest.approx(0.052, abs=0.002))
    # measured 0.225 s from the paper's initial state (history), 0.289 s after the ramp's start
    assert 0.15 < r["measured_settling_s"] < 0.4 < r["finite_time_bound_s"] == pytest.approx(1.6, abs=0.05)
