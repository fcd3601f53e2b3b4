"""The laws as functions: identities, regularisation, robust terms, saturation, conditions."""

import math

import pytest
from reference_chain import coriolis_matrix
from teleop.shared.model.arm import REMOTE_ARM, REMOTE_THETA_NOMINAL
from teleop.shared.model.chain import gravity_torque, mass_matrix
from teleop.shared.model.kernel import _signed_power as signed_power
from teleop.shared.model.laws import (
    DelayedFiniteTimeLaw,
    FiniteTimeLaw,
    PDdLaw,
    regularised_power,
    saturate,
    smooth_signed_power,
)


def test_regularised_power_continuous_and_bounded_slope():
    a, x0 = 0.5, 1e-3
    inside, _ = regularised_power(x0 * (1 - 1e-12), 1.0, a, x0)
    outside, _ = regularised_power(x0 * (1 + 1e-12), 1.0, a, x0)
    assert inside == pytest.approx(outside, rel=1e-9)
    assert inside == pytest.approx(x0**a, rel=1e-9)
    _, slope0 = regularised_power(0.0, 1.0, a, x0)
    assert slope0 == pytest.approx(x0 ** (a - 1))  # finite at e = 0
    phi, dphi = regularised_power(-0.04, 2.0, a, x0)
    assert phi == pytest.approx(-signed_power(0.04, a))
    assert dphi == pytest.approx(a * 0.04 ** (a - 1) * 2.0)


def test_smooth_signed_power_continuous_bounded_slope_and_close_to_psi():
    a, x0 = 0.5, 0.2
    xs = [k * 1e-4 for k in range(-20000, 20001)]  # -2 .. 2 rad/s
    ys = [smooth_signed_power(x, a, x0) for x in xs]
    slopes = [(y1 - y0) / 1e-4 for y0, y1 in zip(ys, ys[1:], strict=False)]
    assert max(slopes) <= x0 ** (a - 1) * (1 + 1e-6)  # bounded slope: x0^(a-1) at 0, its largest
    assert min(slopes) > 0.0  # monotone
    assert max(abs(y1 - y0) for y0, y1 in zip(ys, ys[1:], strict=False)) < 1e-3  # continuous (no jump)
    assert smooth_signed_power(0.0, a, x0) == 0.0
    assert smooth_signed_power(-0.7, a, x0) == -smooth_signed_power(0.7, a, x0)  # odd
    for x in (2.0, 5.0):  # far outside the layer it is psi(x)^a: ratio (1 + x0^2/x^2)^((a-1)/2)
        assert smooth_signed_power(x, a, x0) / signed_power(x, a) == pytest.approx((1 + x0**2 / x**2) ** ((a - 1) / 2))
        assert smooth_signed_power(x, a, x0) == pytest.approx(signed_power(x, a), rel=0.01)
    assert smooth_signed_power(0.3, a, 0.0) == signed_power(0.3, a)  # s0 = 0: the paper's term
    # the paper's psi(s)^a has an unbounded slope at 0: the chord over 1e-8 is 1e4
    assert signed_power(1e-8, a) / 1e-8 == pytest.approx(1e4)


def test_robust_terms_bounded_by_their_gains():
    """delta w of eq. 19 is d s / |s| outside its layer, (d / eps) s inside; delta Theta of eq. 18 moves
    the model torque by at most gamma |Y| (here: Law 1 with and without each term)."""
    th = tuple(REMOTE_ARM.theta)
    q, e, de, w0 = (0.5, 0.5), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0)
    bare = FiniteTimeLaw(th, gamma=0.0, d=0.0)
    with_d = FiniteTimeLaw(th, gamma=0.0, d=2.0, eps=0.05)
    for dq in ((3.0, 4.0), (0.003, 0.004)):
        dw = [a - b for a, b in zip(bare.step(q, dq, e, de, w0).tau, with_d.step(q, dq, e, de, w0).tau, strict=True)]
        s = math.hypot(*dq)
        assert math.hypot(*dw) == pytest.approx(2.0 if s > 0.05 else 2.0 / 0.05 * s, rel=1e-9)
    with_gamma = FiniteTimeLaw(th, gamma=0.6, theta_threshold=0.1, d=0.0)
    far = [a - b for a, b in zip(bare.step(q, (3.0, 4.0), e, de, w0).tau, with_gamma.step(q, (3.0, 4.0), e, de, w0).tau,
                                 strict=True)]  # fmt: skip
    assert 0.0 < math.hypot(*far) <= 0.6 * 20.0  # |delta Theta| = gamma, |Y| < 20 here (g ~ 9.8 per entry)


@pytest.mark.parametrize("s0", [0.0, 0.2])
def test_law2_reduces_to_closed_loop_identity_with_exact_model(s0):
    """With Theta0 = Theta and no robust term, tau = M lam e' + C lam e + g - k_t s + k_d e' - k_s psi(s)^beta
    (s0 = 0: the paper's term; s0 > 0: the smoothed one)."""
    th = tuple(REMOTE_ARM.theta)
    law = DelayedFiniteTimeLaw(th, gamma=0.0, s0=s0)
    q, dq, e, de = (0.8, 0.4), (0.3, -0.2), (0.05, -0.02), (0.1, 0.2)
    out = law.step(q, dq, e, de, (0.0, 0.0))
    m, c, g = (
        mass_matrix(th, q),
        coriolis_matrix(th, q, dq),
        gravity_torque(th, q),
    )  # numpy (chain.py, reference_chain.py)
    lam = law.lam
    s = (dq[0] - lam * e[0], dq[1] - lam * e[1])
    for i in range(2):
        expected = (
            lam * (m[i][0] * de[0] + m[i][1] * de[1])
            + lam * (c[i][0] * e[0] + c[i][1] * e[1])
            + g[i]
            - law.k_t * s[i]
            + law.k_d * de[i]
            - law.k_s * smooth_signed_power(s[i], law.beta, s0)
        )
        assert out.tau[i] == pytest.approx(expected, rel=1e-12, abs=1e-12)
    assert out.s == pytest.approx(s)


def test_law1_sliding_variable_and_disturbance_estimate():
    th = tuple(REMOTE_ARM.theta)
    law = FiniteTimeLaw(th, gamma=0.0, d=0.0)
    w0 = (0.3, -0.1)
    base = law.step((0.5, 0.5), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
    shifted = law.step((0.5, 0.5), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), w0)
    # at rest with e = 0: s = 0, so tau = g(q) - w0 exactly
    assert base.tau == pytest.approx(tuple(gravity_torque(th, (0.5, 0.5))))
    assert shifted.tau == pytest.approx((base.tau[0] - w0[0], base.tau[1] - w0[1]))


def test_pdd_is_gravity_compensated_coupling():
    law = PDdLaw(REMOTE_THETA_NOMINAL, k_p=40.0, b=20.0)
    q = (1.0, 0.2)
    g = gravity_torque(REMOTE_THETA_NOMINAL, q)  # numpy (chain.py)
    out = law.step(q, (0.1, 0.0), (0.01, -0.02), (0.0, 0.0), (0.0, 0.0))
    assert out.tau == pytest.approx((40 * 0.01 - 20 * 0.1 + g[0], 40 * -0.02 + g[1]))


def test_saturation_per_joint_and_flag():
    assert saturate((300.0, -300.0), (200.0, 100.0)) == (200.0, -100.0)
    law = PDdLaw(REMOTE_THETA_NOMINAL, k_p=1e4, torque_limit=(50.0, 50.0))
    out = law.step((0.0, 0.0), (0.0, 0.0), (1.0, -1.0), (0.0, 0.0), (0.0, 0.0))
    assert out.saturated and max(abs(out.tau[0]), abs(out.tau[1])) <= 50.0
