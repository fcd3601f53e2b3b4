"""Cost of one :meth:`teleop.remote_station.world.ArmWorld.step` (all its substeps), free and in contact.

    python -m teleop.tools.bench.world [--steps 20000] [--dt 0.001] [--substeps 1 2 4]

Median and p99 per step (us) per substep count: ``free`` (no wall, swinging under gravity, a little
damping) and ``contact`` (held against a wall at x = 0.25 m by a 20 N push plus gravity compensation,
so the post-solve callback runs every substep). Target: <= 15 us a 1 ms step; p99 shows the VM's stalls.
"""

from __future__ import annotations

import argparse
import gc
import statistics
import time
from collections.abc import Callable, Sequence

import numpy as np
from teleop.remote_station.world import ArmWorld, WallParams, WorldParams
from teleop.shared.histogram import percentile
from teleop.shared.model.arm import REMOTE_ARM, Vec2
from teleop.shared.model.chain import gravity_torque, joint_torque_from_force
from teleop.shared.runtime.cli import command_parser

TARGET_US = 15.0


def _time_steps(world: ArmWorld, policy: Callable[[ArmWorld], Vec2], steps: int, dt: float) -> tuple[float, float, int]:
    """Median and p99 (us) of ``world.step`` alone, and how many steps were in contact."""
    durations: list[int] = []
    append = durations.append
    clock = time.perf_counter_ns
    contacts = 0
    for _ in range(steps):
        tau = policy(world)
        t0 = clock()
        world.step(tau, dt)
        append(clock() - t0)
        contacts += world.in_contact
    return statistics.median(durations) / 1e3, percentile(durations, "p99") / 1e3, contacts


def _free_policy(world: ArmWorld) -> Vec2:
    dq = world.dq
    return (-0.1 * dq[0], -0.1 * dq[1])


def _push_policy(world: ArmWorld) -> Vec2:
    arm = world.arm
    q, dq = world.q, world.dq
    g = gravity_torque(arm.theta, np.asarray(q), arm.gravity)
    push = joint_torque_from_force(arm, np.asarray(q), np.array([20.0, 0.0]))
    return (g[0] + push[0] - 3.0 * dq[0], g[1] + push[1] - 3.0 * dq[1])


def bench(substeps: int, steps: int, dt: float) -> list[tuple[str, float, float, int]]:
    """Rows (case, median us, p99 us, steps in contact) for one substep count."""
    rows = []
    free = ArmWorld(REMOTE_ARM, (1.0, 1.2), params=WorldParams(substeps=substeps))
    rows.append(("free", *_time_steps(free, _free_policy, steps, dt)))
    params = WorldParams(substeps=substeps, wall=WallParams(x=0.25))
    contact = ArmWorld(REMOTE_ARM, (0.9, 1.2), params=params)
    for _ in range(int(round(1.0 / dt))):  # settle against the wall first (untimed)
        contact.step(_push_policy(contact), dt)
    rows.append(("contact", *_time_steps(contact, _push_policy, steps, dt)))
    return rows


def build_parser() -> argparse.ArgumentParser:
    parser = command_parser(
        "python -m teleop.tools.bench.world",
        "Cost of one step of the remote's pymunk world (all its substeps), free and in contact.",
        "python -m teleop.tools.bench.world --steps 20000 --substeps 1 2 4",
    )
    parser.add_argument("--steps", type=int, default=20000, help="timed steps per case")
    parser.add_argument("--dt", type=float, default=1e-3, help="world step length (s)")
    parser.add_argument("--substeps", type=int, nargs="+", default=[1, 2, 4], help="substep counts to compare")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    default = WorldParams()
    print(
        f"ArmWorld.step cost, {args.steps} steps of {args.dt * 1e3:g} ms "
        f"(default substeps = {default.substeps}, iterations = {default.iterations}; "
        f"target <= {TARGET_US:g} us)"
    )
    print(
        f"{'substeps':>8} {'case':>8} {'median us':>10} {'p99 us':>8} {'us/substep':>10} {'contact':>8} {'target':>6}"
    )
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        for n in args.substeps:
            for case, median, p99, contacts in bench(n, args.steps, args.dt):
                ok = "ok" if median <= TARGET_US else "OVER"
                print(
                    f"{n:>8} {case:>8} {median:>10.2f} {p99:>8.2f} {median / n:>10.2f} "
                    f"{contacts / args.steps:>8.0%} {ok:>6}"
                )
    finally:
        gc.enable()
        gc.unfreeze()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
