"""The paper's arm presets as chains (shared/model/arm.py); the chain's identities are in tests/test_chain.py."""

import numpy as np
import pytest
import reference_2dof as ref
import reference_chain as rc
from teleop.shared.model.arm import (
    ARM_PRESETS,
    LOCAL_ARM,
    REMOTE_ARM,
    forward_kinematics,
)

LOCAL_THETA_PRINTED = (0.99, 0.12, 0.28, 1.02, 0.20)  # the paper's true Theta of each arm (section 3.1)
REMOTE_THETA_PRINTED = (2.14, 0.38, 0.47, 2.0, 0.48)


@pytest.mark.parametrize(("arm", "printed"), [(LOCAL_ARM, LOCAL_THETA_PRINTED), (REMOTE_ARM, REMOTE_THETA_PRINTED)])
def test_theta_from_physical_matches_paper(arm, printed):
    for computed, value in zip(arm.theta, printed, strict=True):
        assert abs(computed - value) <= 0.01


@pytest.mark.parametrize("name", sorted(ARM_PRESETS))
def test_presets_are_the_paper_arms_unchanged_in_value(name):
    """The chain presets hold the paper's link values and their Theta is the closed-form one (section 3.1)."""
    model = ARM_PRESETS[name]
    old = ref.LOCAL_ARM if name == "paper_local" else ref.REMOTE_ARM
    assert model.n == 2 and model.lengths == (old.l1, old.l2) and model.mass == (old.m1, old.m2)
    assert model.com == (old.lc1, old.lc2) and model.inertia == (old.I1, old.I2) and model.gravity == old.gravity
    np.testing.assert_allclose(model.theta, old.theta, rtol=0, atol=1e-15)


def test_forward_kinematics_gives_the_joint_points_as_tuples():
    q = (0.7, -0.4)
    elbow, tip = forward_kinematics(REMOTE_ARM, q)
    ref_elbow, ref_tip = ref.forward_kinematics(ref.REMOTE_ARM, q)
    np.testing.assert_allclose([*elbow, *tip], [*ref_elbow, *ref_tip], rtol=0, atol=1e-15)
    assert tip == tuple(rc.end_effector(REMOTE_ARM, np.array(q)))
