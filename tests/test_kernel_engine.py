"""The kernel engine (one compiled call per run) against the stations engine (Python stations).

The engine mirrors the stations operation by operation and calls the same compiled functions
(``coupled``, ``_plant_step``, ``wall_step``); every float operation of the glue is the same
IEEE double operation in the same order, so the traces are not merely close: they are equal,
bit for bit, and so are the sweep's metrics. (The finite-time laws' ``|s|^beta`` would amplify
any rounding difference to ~1e-8 rad over 35 s; none appears.) The paper scenarios run with the
remote physics set to ``fast-wall`` or ``model`` (the engine cannot run pymunk); further
scenarios drive the paths the paper's do not reach: jitter, bursty loss, duplicates, link
timeouts, latched and auto-recovered reflexes, the velocity low-pass, receiver-time derivative,
the sent velocity, Theorem 2's initial history.
"""

from __future__ import annotations

import copy
import os
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from teleop.shared.core.kernel_engine import _line_schedule, _profile_schedule, kernel_engine_supports
from teleop.shared.core.scenario import Scenario, parse_scenario, resolve_scenario_path
from teleop.shared.protocol.channel import DelayLine
from teleop.shared.protocol.delay import ConstantDelay, SinusoidDelay
from teleop.tools.sim import main, simulate, simulate_kernel
from teleop.tools.sweep.runner import metrics_row


def scenario(name: str, physics: str, **tables: Any) -> Scenario:
    """Scenario ``name`` with [remote] physics overridden and ``tables`` merged in (dotted keys: nested)."""
    path = resolve_scenario_path(name)
    doc = tomllib.loads(path.read_text())
    doc["remote"]["physics"] = physics
    for dotted, value in tables.items():
        node = doc
        *head, last = dotted.split(".")
        for key in head:
            node = node.setdefault(key, {})
        node[last] = copy.deepcopy(value)
    return parse_scenario(doc, path=str(path))


def assert_same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert set(a) == set(b)
    for key in a:
        assert a[key].shape == b[key].shape, key
        same = np.array_equal(a[key], b[key], equal_nan=True)
        if not same:
            bad = np.nonzero(~np.isclose(a[key], b[key], rtol=0.0, atol=0.0, equal_nan=True).reshape(len(a[key]), -1)
                             .all(axis=1))[0]  # fmt: skip
            diff = np.nanmax(np.abs(a[key] - b[key]))
            raise AssertionError(f"{key}: differs from t = {a['t'][bad[0]]:.3f} s (max |diff| {diff:.3g})")


@pytest.mark.parametrize(
    ("name", "physics", "duration"),
    [
        ("paper-law1", "fast-wall", 2.0),
        ("paper-law2", "fast-wall", 2.0),
        ("paper-pdd", "model", 2.0),
        ("paper-3dof-law2", "fast-wall", 2.0),
        ("paper-3dof-law2", "model", 1.0),
    ],
)
def test_the_paper_scenarios_give_the_stations_trace(name: str, physics: str, duration: float) -> None:
    sc = scenario(name, physics)
    assert kernel_engine_supports(sc) is None
    stations, _ = simulate(sc, duration=duration, engine="stations")
    kernel, _, counters = simulate_kernel(sc, duration=duration)
    assert_same(stations, kernel)
    assert counters["local"]["received"] > 0.5 * duration / sc.dt


def test_paper_law2_fast_wall_whole_run_and_its_sweep_metrics() -> None:
    """The full 35 s (free motion, contact, the 60 N m pulse, release): same trace, same metrics row."""
    sc = scenario("paper-law2", "fast-wall")
    stations, _ = simulate(sc, engine="stations")
    kernel, _ = simulate(sc, engine="kernel")
    assert_same(stations, kernel)
    assert np.hypot(*kernel["f_contact"].T).max() > 10.0  # the run reached the wall
    assert metrics_row(stations, sc) == metrics_row(kernel, sc)


ROUGH = {
    "channel.local_to_remote": {
        "delay": {"kind": "constant", "seconds": 0.02},
        "jitter": {"distribution": "uniform", "spread": 0.01},
        "loss": {"kind": "gilbert_elliott", "p_good_to_bad": 0.002, "p_bad_to_good": 0.01},
        "duplicate": 0.05,
    },
    "channel.remote_to_local": {
        "delay": {"kind": "constant", "seconds": 0.03},
        "jitter": {"distribution": "normal", "spread": 0.004},
        "loss": {"kind": "bernoulli", "p": 0.05},
        "fifo": True,
    },
}


@pytest.mark.parametrize(
    "station",
    [
        {
            "coupling": {"derivative_tau": 0.01, "derivative_time": "receiver"},
            "safety": {"recovery": "auto", "backoff_s": 0.2, "coordination_error": 0.2},
        },
        {
            "coupling": {"peer_velocity": "sent", "start": "history", "velocity_limit": 0.6, "rearm_after": 0.02},
            "safety": {"recovery": "auto", "backoff_s": 0.1, "backoff_factor": 1.5, "max_auto_rearms": 5},
        },
        {"coupling": {"link_timeout": 0.02, "ramp_time": 0.0}},
    ],
    ids=["lowpass-receiver-coordination", "sent-history-velocity", "short-timeout-no-ramp"],
)
def test_rough_channels_holds_and_reflexes_give_the_stations_trace(station: dict[str, Any]) -> None:
    sc = scenario("paper-law2", "fast-wall", **ROUGH, station=station)
    stations, _ = simulate(sc, duration=3.0, engine="stations")
    kernel, _, counters = simulate_kernel(sc, duration=3.0)
    assert_same(stations, kernel)
    holding = [(np.asarray(kernel[f"mode_{s}"]) == 3).any() for s in ("l", "r")]
    assert any(holding), "the scenario was meant to reach a hold"


@pytest.mark.parametrize(
    "profile",
    [
        SinusoidDelay(0.0101, ((0.01, 40.0, 0.3),)),  # clamps at 0 at times, ties at the tick edges
        SinusoidDelay.paper_T_l(),  # two terms, 35 s of the paper's scenario
        ConstantDelay(0.0125),  # half a tick: every release on a tick edge
        ConstantDelay(0.0),
    ],
    ids=["clamped", "paper", "constant-tie", "zero"],
)
def test_the_profile_schedule_is_the_delay_lines(profile: ConstantDelay | SinusoidDelay) -> None:
    """The direct path (a deterministic profile, all ticks at once in numpy) gives what feeding the
    DelayLine itself gives."""
    steps, dt = (35000 if profile == SinusoidDelay.paper_T_l() else 3000), 1e-3
    direct = _profile_schedule(profile, steps, dt)
    fed = _line_schedule(DelayLine(profile, seed=3), steps, dt)
    assert np.array_equal(direct, fed) and len(direct) > 0.9 * steps


def test_pymunk_is_refused_with_the_reason(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sc = scenario("paper-law2", "pymunk")
    why = kernel_engine_supports(sc)
    assert why is not None and "pymunk" in why
    with pytest.raises(ValueError, match="pymunk"):
        simulate(sc, duration=0.1, engine="kernel")
    assert main(["--scenario", "paper-law2", "--engine", "kernel", "--duration", "0.1", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        len(err) == 1 and err[0].startswith("teleop-sim: --engine kernel cannot run paper-law2") and "pymunk" in err[0]
    )


def test_two_kernel_runs_are_equal() -> None:
    sc = scenario("paper-law2", "fast-wall", **ROUGH)
    a, _, _ = simulate_kernel(sc, duration=1.0)
    b, _, _ = simulate_kernel(sc, duration=1.0)
    assert_same(a, b)


def test_without_numba_the_same_source_gives_the_same_trace(tmp_path: Path) -> None:
    """TELEOP_NO_NUMBA=1: the engine runs as plain Python (slow: a short run) and agrees."""
    out = tmp_path / "plain.npz"
    code = (
        "import sys, numpy as np; sys.path.insert(0, sys.argv[2]);"
        "from test_kernel_engine import scenario; from teleop.tools.sim import simulate_kernel;"
        "from teleop.shared.model import kernel; assert not kernel.COMPILED;"
        "tr, _, _ = simulate_kernel(scenario('paper-law2', 'fast-wall'), duration=0.3); np.savez(sys.argv[1], **tr)"
    )
    env = {**os.environ, "TELEOP_NO_NUMBA": "1"}
    subprocess.run([sys.executable, "-c", code, str(out), str(Path(__file__).parent)], env=env, check=True,
                   timeout=300)  # fmt: skip
    plain = dict(np.load(out))
    compiled, _, _ = simulate_kernel(scenario("paper-law2", "fast-wall"), duration=0.3)
    assert set(plain) == set(compiled)
    for key in plain:
        np.testing.assert_allclose(plain[key], compiled[key], rtol=0.0, atol=1e-12, equal_nan=True, err_msg=key)


def test_cli_auto_takes_the_kernel_and_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = resolve_scenario_path("paper-law2").read_text().replace('physics = "pymunk"', 'physics = "fast-wall"')
    path = tmp_path / "fw.toml"
    path.write_text(text)
    assert main(["--scenario", str(path), "--duration", "0.5", "--no-plots", "--out", str(tmp_path / "o")]) == 0
    import json

    meta = json.loads((tmp_path / "o" / "meta.json").read_text())
    assert meta["engine"] == {"name": "kernel", "why": "the kernel engine supports it"}
    assert "engine: kernel" in capsys.readouterr().out


def test_a_singular_arm_inside_the_wall_is_a_diverged_plant_not_an_exception() -> None:
    """Stretched straight into the wall (q = 0: J^T n = 0, an infinite effective mass along the
    normal) the contact solve is singular: compiled code raised ZeroDivisionError here; now the
    step's state is non-finite, the plant reports ``diverged`` and both engines run on (the
    station counts faults and holds), with the same trace."""
    from teleop.shared.core.scenario import WallParams
    from teleop.shared.model import kernel as kern
    from teleop.shared.model.arm import REMOTE_ARM
    from teleop.shared.model.contact import WallPlant

    plant = WallPlant(REMOTE_ARM, (0.0, 0.0), (0.0, 0.0), wall=WallParams(x=1.0, friction=0.3))
    plant.step((0.0, 0.0), 1e-3)
    assert plant.diverged and plant.q == (0.0, 0.0) and plant.dq == (0.0, 0.0)
    x, c = kern.pack_state((0.0, 0.0), (0.0, 0.0)), np.zeros(kern.C_HEAD + 2)
    kern.wall_step(kern.pack_plant(REMOTE_ARM), plant._wall, x, np.zeros(2), 1e-3, c)
    assert not np.isfinite(np.concatenate((x[:4], c[: kern.C_HEAD]))).all()

    sc = scenario("paper-law2", "fast-wall", **{"remote.q0": [0.0, 0.0], "wall.x": 1.0})
    stations, _ = simulate(sc, duration=0.3, engine="stations")
    compiled, _, counters = simulate_kernel(sc, duration=0.3)
    assert_same(stations, compiled)
    assert counters["remote"]["faults"] > 0
    assert np.isfinite(compiled["q_r"]).all()
