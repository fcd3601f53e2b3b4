"""Tick rates of the field's haptic devices (1, 2, 4 kHz): ``--rate`` in every command that runs a
station, checked by one function; the law converging at 4 kHz as at 1 kHz; a daemon pair at 4 kHz."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
from teleop.shared.core.scenario import load_scenario
from teleop.shared.core.trace import load_trace
from teleop.shared.runtime.cli import UsageError
from teleop.shared.runtime.daemon_cli import rate_flag
from teleop.tools.sim import simulate, with_rate


@pytest.mark.parametrize("text", ["1000", "2000", "4000", "10", "10000", " 4e3"])
def test_rate_flag_takes_the_daemons_range(text):
    assert rate_flag(text) == float(text)


@pytest.mark.parametrize(
    ("text", "needle"),
    [("0", ">= 10"), ("-5", ">= 10"), ("1e9", "<= 10000"), ("abc", "a number"), ("nan", "finite"), ("inf", "finite")],
)
def test_rate_flag_refuses_with_one_clear_message(text, needle):
    with pytest.raises(UsageError, match="--rate") as exc:
        rate_flag(text)
    assert needle in str(exc.value)


def test_pair_passes_the_checked_rate_to_the_daemons_exactly():
    """teleop-demo / teleop-soak hand both daemons the very rate they checked (and the soak's probe ticks at)."""
    import argparse

    from teleop.tools.pair import live_flags

    flags = live_flags(argparse.Namespace(rate=1234.5678), "local")
    assert float(flags[flags.index("--rate") + 1]) == 1234.5678


def test_sim_rate_sets_dt_and_refuses_a_dt_beyond_a_scenarios():
    scenario = load_scenario("paper-law2")
    assert with_rate(scenario, "4000").dt == 0.00025
    with pytest.raises(UsageError, match="--rate must be >= 20 Hz"):
        with_rate(scenario, "10")


@pytest.mark.multiprocess
@pytest.mark.parametrize("module", ["local_station", "teleop.tools.demo", "teleop.tools.soak", "teleop.tools.sim"])
@pytest.mark.parametrize("value", ["0", "abc", "1e9"])
def test_every_command_refuses_a_bad_rate_in_one_line(module, value, tmp_path):
    argv = [sys.executable, "-m", module, "--rate", value]
    if module != "local_station":
        argv += ["--out", str(tmp_path / "out")]
    if module == "teleop.tools.soak":
        argv += ["--duration", "1"]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=90)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and "--rate" in lines[0], (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr and "usage:" not in proc.stderr


def settled_error(trace: dict) -> tuple[float, float]:
    """(max |q_l - q_r|, max |e_l|) over the settled phase [5, 10) s."""
    t = trace["t"]
    mask = (t >= 5.0) & (t < 10.0)
    gap = float(np.abs(trace["q_l"][mask] - trace["q_r"][mask]).max())
    e_l = float(np.abs(trace["e_l"][mask]).max())
    return gap, e_l


def test_law2_converges_at_4khz_as_at_1khz():
    """The laws are algebraic and every time constant of the station is in seconds: at dt = 0.25 ms
    paper-law2 settles to the same coordination error as at 1 ms (measured: 0.0057 / 0.0031 rad at
    both rates, teleop-sim --rate 1000 / 4000), here within 10 % or 1e-4 rad."""
    base = load_scenario("paper-law2")
    one, _ = simulate(base, duration=10.0, engine="auto")
    four, _ = simulate(dataclasses.replace(base, dt=0.00025), duration=10.0, engine="auto")
    assert len(four["t"]) == 4 * len(one["t"])
    assert np.allclose(np.diff(four["t"]), 0.00025)
    for a, b in zip(settled_error(one), settled_error(four), strict=True):
        assert a < 1e-2 and b < 1e-2, (a, b)
        assert abs(a - b) <= max(0.1 * a, 1e-4), (a, b)


@pytest.mark.multiprocess
@pytest.mark.long  # 4 kHz daemons take ~60 % of a core each, ~10 s: alone, in make test-long (CI runs it)
@pytest.mark.timing
def test_daemon_pair_at_4khz_couples_and_tracks(tmp_path, free_port):
    """One real ``teleop-demo --rate 4000`` of 6 s: both daemons couple, hold the 4 kHz grid and
    track (|e| < 0.1 rad over [5, 6) s, as the 1 kHz demo test asks).

    The deadline rate (the grid's ticks, run or missed, per second) is the clock's: 4000.1 Hz
    measured (on a loaded VM missing 2.5-3.3 % of its ticks), so +-1 % as at 1 kHz. The ticks
    actually run fall with the CPU the VM gives (3 870-3 900 Hz measured): above 2 000 Hz says only
    that the pair ran at 4 kHz and not at the default 1 kHz."""
    port = free_port()
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "teleop.tools.demo", "--rate", "4000", "--duration", "6",
                           "--viewer", "none", "--out", str(out), "--port", str(port), "--session", f"test{port}"],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-2000:])
    summary = json.loads((out / "summary.json").read_text())
    for side, key in (("local", "e_l"), ("remote", "e_r")):
        s = summary[side]
        assert s["coupling"]["mode"] == "coupled" and s["coupling"]["holds"] == 0, (side, s["coupling"]["mode"])
        assert abs(s["deadline_rate_hz"] - 4000.0) <= 40.0, (side, s["deadline_rate_hz"])
        assert s["rate_hz"] > 2000.0, (side, s["rate_hz"])
        trace = load_trace(out / f"{side}.npz")
        steps = np.diff(trace["t"]) * 4000.0  # each row on the 0.25 ms grid
        assert np.allclose(steps, np.round(steps), atol=1e-3), side
        t = trace["t_scenario"] if "t_scenario" in trace else trace["t"]
        mask = (t >= 5.0) & (t < 6.0)
        assert mask.sum() > 2000, (side, int(mask.sum()))
        assert float(np.abs(trace[key][mask]).max()) < 0.1, side
