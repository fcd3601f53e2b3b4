"""The paper's arms (Dao, Nguyen, Liu 2021, section 3.1) as chains, and the nominal vectors their controllers believe.

Every arm is a :class:`~teleop.shared.model.chain.ChainModel` (n links; the maths is in
:mod:`teleop.shared.model.chain` and, for the tick, :mod:`teleop.shared.model.kernel`). The
paper's two 2-DoF arms are the presets below, unchanged in value; their Theta in the chain's
layout ``[K1, b12, K2, a1, a2]`` is the paper's ``[T1, ..., T5]`` entry by entry (the conventions: chain's).
"""

from __future__ import annotations

import numpy as np
from teleop.shared.model.chain import ChainModel, JointVec
from teleop.shared.model.chain import forward_kinematics as _points

Vec2 = tuple[float, float]
"""A point or force in the plane (m or N, world frame): (x, y). Joint vectors are :data:`JointVec`."""

Theta = tuple[float, ...]
"""A parameter vector, p = n (n + 3) / 2 entries in the chain's layout (5 for the paper's arms)."""

# The paper's two arms (section 3.1) and the nominal vectors its controllers believe.
LOCAL_ARM = ChainModel.uniform_links(mass=(1.4, 1.0), inertia=(0.22, 0.24), length=(0.6, 0.4))
REMOTE_ARM = ChainModel.uniform_links(mass=(1.8, 1.6), inertia=(0.35, 0.33), length=(0.8, 0.6))
LOCAL_THETA_NOMINAL: Theta = (0.56, 0.23, 0.19, 0.97, 0.18)
REMOTE_THETA_NOMINAL: Theta = (1.63, 0.42, 0.44, 1.95, 0.5)

ARM_PRESETS: dict[str, ChainModel] = {"paper_local": LOCAL_ARM, "paper_remote": REMOTE_ARM}
THETA_NOMINAL_PRESETS: dict[str, Theta] = {"paper_local": LOCAL_THETA_NOMINAL, "paper_remote": REMOTE_THETA_NOMINAL}


def forward_kinematics(model: ChainModel, q: JointVec) -> tuple[Vec2, ...]:
    """Positions (m, base frame) of joints 2..n and the end effector, as plain tuples (n points; the
    last is the end effector): :func:`teleop.shared.model.chain.forward_kinematics` without the base."""
    return tuple((float(x), float(y)) for x, y in _points(model, np.asarray(q, dtype=np.float64))[1:])
