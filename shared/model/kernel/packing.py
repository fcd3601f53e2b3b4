"""The kernel's arrays packed from Python objects (``pack_*``)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from teleop.shared.model.chain import ChainModel, n_params
from teleop.shared.model.kernel.laws import _GAIN_NAMES, G_GRAVITY, G_HAS_LIMIT, G_HEAD, G_KIND, G_LAM, G_N
from teleop.shared.model.kernel.warming import _compile_if_cold

# -- packing (Python) ----------------------------------------------------------------------


def _n_from_p(p: int) -> int:
    n = int(round((math.sqrt(9.0 + 8.0 * p) - 3.0) / 2.0))
    if n < 1 or n_params(n) != p:
        raise ValueError(f"Theta0 has {p} entries: not n (n + 3) / 2 for any number of joints n")
    return n


def pack_plant(model: ChainModel) -> np.ndarray:
    """``[n, gravity, Theta (p), friction (n)]`` of a chain, float64 (the model plant's truth)."""
    _compile_if_cold()
    return np.concatenate(([float(model.n), model.gravity], model.theta, model.friction)).astype(np.float64)


def pack_gains(
    kind: int, theta0: Sequence[float], gravity: float, torque_limit: Sequence[float] | None, **values: float
) -> np.ndarray:
    """The gains array of a law of ``kind`` (:data:`LAW1` ... :data:`HOLD`): n from the length of Theta0.

    ``values`` by name: lam, k_t, k_s, k_d, sigma, s_exp (rho or beta), gamma, threshold, d, eps,
    e0, s0, k_p, b, damping (the ones a kind does not read stay 0).
    """
    _compile_if_cold()
    th = np.asarray(theta0, dtype=np.float64)
    n = _n_from_p(th.shape[0])
    head = np.zeros(G_HEAD + n)
    head[G_KIND] = kind
    head[G_N] = n
    head[G_GRAVITY] = gravity
    for name, value in values.items():
        head[G_LAM + _GAIN_NAMES.index(name)] = value
    if torque_limit is not None:
        if len(torque_limit) != n:
            raise ValueError(f"torque_limit must have {n} entries (one per joint), got {len(torque_limit)}")
        head[G_HAS_LIMIT] = 1.0
        head[G_HEAD:] = torque_limit
    return np.concatenate((head, th))


def pack_wall(
    lengths: Sequence[float], *, x: float, y_min: float, y_max: float, depth: float, radius: float, mu: float,
    omega: float, zeta: float, substeps: int, enabled: bool = True,
) -> np.ndarray:  # fmt: skip
    """The ``wall`` array of :func:`wall_step` (layout ``W_*``, then the n link lengths in m)."""
    if substeps < 1:
        raise ValueError(f"pack_wall: substeps must be >= 1, got {substeps}")
    head = [x, y_min, y_max, depth, radius, mu, omega, zeta, float(substeps), 1.0 if enabled else 0.0]
    return np.array([*head, *lengths], dtype=np.float64)


def pack_safety(
    q_min: Sequence[float], q_max: Sequence[float], torque_limit: Sequence[float], *, soft_margin: float,
    soft_stiffness: float, soft_damping: float, max_step: float,
) -> np.ndarray:  # fmt: skip
    """The ``safety`` array of :func:`coupled`: the soft zone, the rate limit (N m per tick), the
    hard joint limits (rad, n each) and the side's torque limit (N m, n)."""
    n = len(torque_limit)
    if len(q_min) != n or len(q_max) != n:
        raise ValueError(f"pack_safety: q_min, q_max and torque_limit must have {n} entries")
    head = [soft_margin, soft_stiffness, soft_damping, max_step]
    return np.array([*head, *q_min, *q_max, *torque_limit], dtype=np.float64)


def pack_state(
    q: Sequence[float] | np.ndarray,
    dq: Sequence[float] | np.ndarray,
    e: Sequence[float] | np.ndarray | None = None,
    de: Sequence[float] | np.ndarray | None = None,
    w0: Sequence[float] | np.ndarray | None = None,
    tau_extra: Sequence[float] | np.ndarray | None = None,
) -> np.ndarray:
    """``x = [q, dq, e, de, w0, tau_extra]`` (6 n,), float64; omitted parts are zero."""
    n = len(q)
    parts = [q, dq, e, de, w0, tau_extra]
    x = np.zeros(6 * n)
    for k, part in enumerate(parts):
        if part is not None:
            if len(part) != n:
                raise ValueError(f"pack_state: every part must have {n} entries, got {len(part)}")
            x[k * n : (k + 1) * n] = part
    return x
