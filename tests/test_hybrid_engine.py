"""The hybrid engine (a compiled call a tick, the pymunk world stepped in Python between) against the
stations engine, on the pymunk scenarios.

``kernel.hybrid_tick`` runs the stations' code of :func:`kernel.run_scenario` (the same compiled
functions: the remote's tick is split at its plant step), and ``ArmWorld.body_stepper`` makes the
same pymunk calls on the same values as ``ArmWorld.step`` and reads the state back with the same
operations as the remote station; so the traces are equal bit for bit, in contact too, and so are
the coupling's counters. The scenarios' set-points are moved earlier so that a run of a few seconds
reaches the wall (the paper's contact phase starts at 10 s).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from teleop.local_station.station import LocalStation
from teleop.remote_station.station import RemoteStation, make_plant
from teleop.remote_station.world import ArmWorld, WorldParams
from teleop.shared.core.kernel_engine import hybrid_engine_supports, kernel_engine_supports, run_hybrid_engine
from teleop.shared.core.scenario import Scenario, WallParams
from teleop.shared.core.trace import TraceRecorder, merge_views
from teleop.shared.model.arm import REMOTE_ARM
from teleop.shared.model.kernel import ENGINE_STATS
from teleop.tools.sim import choose_engine, main, simulate, simulate_kernel
from test_kernel_engine import ROUGH, assert_same, scenario

EARLY_WALL = {  # scenario name: (its own set-points, earlier: into the wall within ~1 s, then off it; duration s)
    "paper-law2": ([{"t": 0.5, "q": [0.0, 1.0]}, {"t": 2.5, "q": [1.3, 1.3]}], 3.0),
    "paper-3dof-law2": ([{"t": 0.3, "q": [0.0, -0.5, -0.2]}, {"t": 2.0, "q": [0.6, -1.2, -0.5]}], 2.5),
    "chain-6dof-law2": ([{"t": 0.2, "q": [0.3, -0.1, -0.1, -0.1, -0.1, -0.1]}], 1.5),
}


def early_wall(name: str, **tables: Any) -> tuple[Scenario, float]:
    """Scenario ``name`` (pymunk) with the set-points of :data:`EARLY_WALL`; (scenario, duration)."""
    setpoints, duration = EARLY_WALL[name]
    return scenario(name, "pymunk", **{"operator.setpoints": setpoints}, **tables), duration


def stations_run(sc: Scenario, duration: float) -> tuple[dict[str, np.ndarray], dict[str, dict[str, int]]]:
    """The stations engine's loop (teleop.tools.sim.simulate), keeping the stations for their counters."""
    local, remote = LocalStation.from_scenario(sc, epoch=1), RemoteStation.from_scenario(sc, epoch=2)
    rec_l, rec_r = TraceRecorder(local.schema), TraceRecorder(remote.schema)
    to_remote: Any = ()
    to_local: Any = ()
    for k in range(int(round(duration / sc.dt))):
        step_l, step_r = local.step(k * sc.dt, to_local), remote.step(k * sc.dt, to_remote)
        to_remote, to_local = step_l.outbox, step_r.outbox
        rec_l.append(step_l.row)
        rec_r.append(step_r.row)
    counters = {}
    for station in (local, remote):
        c = station.coupling
        values = {"faults": c.faults, "holds": c.holds, "velocity_trips": c.velocity_trips, "stalls": c.stalls,
                  "implausible": c.implausible, "received": c.link.received, "suspicious": c.link.suspicious}  # fmt: skip
        counters[station.side_name] = {name: values[name] for name in ENGINE_STATS}
    return merge_views(rec_l.arrays(), rec_r.arrays()), counters


def contact_seconds(trace: dict[str, np.ndarray], dt: float) -> float:
    """How long the wall pushed on the end effector (s; any force: the 3-DoF stylus presses with ~0.5 N)."""
    return float((np.hypot(*trace["f_contact"].T) > 0.0).sum() * dt)


@pytest.mark.parametrize("name", list(EARLY_WALL))
def test_the_pymunk_scenarios_give_the_stations_trace_and_counters(name: str) -> None:
    sc, duration = early_wall(name)
    assert kernel_engine_supports(sc) is not None and hybrid_engine_supports(sc) is None
    stations, counters = stations_run(sc, duration)
    hybrid, _, hybrid_counters = simulate_kernel(sc, duration=duration)
    assert_same(stations, hybrid)
    assert hybrid_counters == counters
    assert contact_seconds(hybrid, sc.dt) > 0.3, "the run was meant to press on the wall"
    assert counters["local"]["received"] > 0.5 * duration / sc.dt


@pytest.mark.parametrize(
    "station",
    [
        {
            "safety": {"recovery": "auto", "backoff_s": 0.2, "coordination_error": 0.2},
            "coupling": {"derivative_tau": 0.01, "derivative_time": "receiver"},
        },
        {"coupling": {"link_timeout": 0.02, "ramp_time": 0.0}},
    ],  # fmt: skip
    ids=["lowpass-receiver-coordination", "short-timeout-no-ramp"],
)
def test_a_rough_channel_with_holds_gives_the_stations_trace_and_counters(station: dict[str, Any]) -> None:
    """Jitter, bursty loss, duplicates, a FIFO line; holds and reflexes; in contact with the wall."""
    sc, duration = early_wall("paper-law2", **ROUGH, station=station)
    stations, counters = stations_run(sc, duration)
    hybrid, _, hybrid_counters = simulate_kernel(sc, duration=duration)
    assert_same(stations, hybrid)
    assert hybrid_counters == counters
    assert counters["local"]["holds"] + counters["remote"]["holds"] > 0, "the scenario was meant to reach a hold"
    assert contact_seconds(hybrid, sc.dt) > 0.1


def test_the_body_stepper_is_step_and_the_read_back_bit_for_bit() -> None:
    """ArmWorld.body_stepper against step() and the properties on a twin world: a push into the
    wall (contact, friction), then off it; the worlds are left in the same state."""
    params = WorldParams(wall=WallParams(x=0.5, friction=0.5))
    a, b = (ArmWorld(REMOTE_ARM, (0.9, 1.2), (0.0, 0.0), params=params) for _ in range(2))
    assert a.body_state() == (*(x.angle for x in a.links), *(x.angular_velocity for x in a.links))
    fast = b.body_stepper(1e-3)
    touched = 0
    for k in range(1500):
        tau = (-25.0 if k < 800 else 30.0, 8.0 - 0.01 * (k % 200))
        a.step(tau, 1e-3)
        phi_w = fast((tau[0] - tau[1], tau[1] - 0.0))  # the torque on each body, as step() applies tau
        assert phi_w == (*a.body_state(), *a.contact_force, *a.tau_e), k
        angles, rates = (0.0, *phi_w[:2]), (0.0, *phi_w[2:4])
        assert tuple(angles[i + 1] - angles[i] for i in range(2)) == a.q == b.q, k
        assert tuple(rates[i + 1] - rates[i] for i in range(2)) == a.dq == b.dq, k
        touched += a.in_contact
        assert (b.in_contact, b.time) == (a.in_contact, a.time)
    assert 100 < touched < 1500, touched
    with pytest.raises(ValueError, match="dt"):
        a.body_stepper(0.0)


def test_the_hybrid_engine_refuses_what_it_does_not_run() -> None:
    fast_wall = scenario("paper-law2", "fast-wall")
    assert "fast-wall" in (hybrid_engine_supports(fast_wall) or "")
    with pytest.raises(ValueError, match="fast-wall"):
        run_hybrid_engine(fast_wall, make_plant(fast_wall), duration=0.1)
    pymunk = scenario("paper-law2", "pymunk")
    assert choose_engine(pymunk) == (
        "hybrid",
        "the hybrid engine supports it (the kernel engine cannot: pymunk physics)",
    )
    assert choose_engine(pymunk, "hybrid")[0] == "hybrid" and choose_engine(fast_wall)[0] == "kernel"
    with pytest.raises(ValueError, match="--engine hybrid cannot run"):
        choose_engine(fast_wall, "hybrid")


def test_cli_auto_takes_the_hybrid_for_pymunk_and_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--scenario", "paper-law2", "--duration", "0.5", "--no-plots", "--out", str(tmp_path / "o")]) == 0
    meta = json.loads((tmp_path / "o" / "meta.json").read_text())
    assert meta["engine"]["name"] == "hybrid" and meta["remote_physics"] == "pymunk"
    assert "engine: hybrid" in capsys.readouterr().out
    fw = tmp_path / "fw.toml"
    fw.write_text((Path(meta["scenario_path"])).read_text().replace('physics = "pymunk"', 'physics = "fast-wall"'))
    assert main(["--scenario", str(fw), "--engine", "hybrid", "--duration", "0.1", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("teleop-sim: --engine hybrid cannot run") and "fast-wall" in err[0]


def test_two_hybrid_runs_are_equal_and_match_simulate() -> None:
    sc, _ = early_wall("paper-law2", **ROUGH)
    a, _ = simulate(sc, duration=1.0, engine="auto")
    b, _, _ = simulate_kernel(sc, duration=1.0)
    assert_same(a, b)


@pytest.mark.slow
def test_paper_law2_whole_run_and_its_sweep_metrics() -> None:
    """The full 35 s with pymunk (free motion, contact, the 60 N m pulse, release): same trace, same
    counters, same metrics row (~10 s: the stations engine's run)."""
    from teleop.shared.core.scenario import load_scenario
    from teleop.tools.sweep.runner import metrics_row

    sc = load_scenario("paper-law2")
    stations, counters = stations_run(sc, sc.duration)
    hybrid, _, hybrid_counters = simulate_kernel(sc)
    assert_same(stations, hybrid)
    assert hybrid_counters == counters
    assert contact_seconds(hybrid, sc.dt) > 5.0
    assert metrics_row(stations, sc) == metrics_row(hybrid, sc)
