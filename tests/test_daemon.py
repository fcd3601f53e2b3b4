"""Both daemons as real processes over Zenoh on loopback (multi-process, marked)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import numpy as np
import pytest

from shared.scenario import load_scenario
from shared.trace import load_trace
from tools.demo import build_parser, run_demo
from tools.netns import netns_unavailable_reason
from tools.sim import simulate

pytestmark = pytest.mark.multiprocess


def demo_args(tmp_path, port: int, duration: float, scenario: str = "paper-law2", session: str | None = None) -> argparse.Namespace:
    return build_parser().parse_args(
        ["--scenario", scenario, "--duration", str(duration), "--viewer", "none", "--out", str(tmp_path),
         "--port", str(port), "--session", session or f"test{port}"]
    )  # fmt: skip


def max_error(trace: dict, key: str, start: float, stop: float) -> float:
    t = trace["t_scenario"] if "t_scenario" in trace else trace["t"]
    mask = (t >= start) & (t < stop)
    return float(np.abs(trace[key][mask]).max())


@pytest.fixture(scope="module")
def law2_demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo-law2")
    code, summary = run_demo(demo_args(out, 17611, 12.0))
    return out, code, summary


def rms_error(trace: dict, key: str, start: float, stop: float) -> float:
    t = trace["t_scenario"] if "t_scenario" in trace else trace["t"]
    mask = (t >= start) & (t < stop)
    return float(np.sqrt((trace[key][mask] ** 2).mean()))


def test_demo_law2_coordinates_in_real_time(law2_demo):
    """|e| < 0.1 rad over [5, 10) s, and the real-time run stays close to teleop-sim.

    "Close": RMS error within 10x the simulator's or 0.01 rad above it, whichever is larger.
    The simulator's error is tiny (~1e-3 rad); the daemons add ~0.5 ms of transport and tick
    phase and, on this VM, missed ticks, worth a few 1e-3 rad.
    """
    out, code, summary = law2_demo
    assert code == 0, summary
    local, remote = load_trace(out / "local.npz"), load_trace(out / "remote.npz")
    e_l, e_r = max_error(local, "e_l", 5, 10), max_error(remote, "e_r", 5, 10)
    assert e_l < 0.1 and e_r < 0.1
    sim, _ = simulate(load_scenario("paper-law2"), duration=10.0)
    for trace, key in ((local, "e_l"), (remote, "e_r")):
        real, ideal = rms_error(trace, key, 5, 10), rms_error(sim, key, 5, 10)
        assert real <= max(10.0 * ideal, ideal + 0.01), (key, real, ideal)


def test_demo_ticks_at_1khz_and_writes_the_summary(law2_demo):
    out, _, summary = law2_demo
    on_disk = json.loads((out / "summary.json").read_text())
    for side in ("local", "remote"):
        s = on_disk[side]
        for key in ("ticks", "rate_hz", "missed_ticks", "lateness_us", "step_cost_us", "link",
                    "transport_latency_us", "emulated_delay_error_us", "clock_offset_us"):  # fmt: skip
            assert key in s, (side, key)
        for key in ("received", "lost", "duplicates", "reordered", "rejected"):
            assert key in s["link"]
        # the grid holds 1000 Hz +- 1% (no drift); ticks actually run lose what the VM's stalls skip
        assert abs(s["deadline_rate_hz"] - 1000.0) <= 10.0, (side, s["deadline_rate_hz"])
        assert s["rate_hz"] >= 900.0, (side, s["rate_hz"], s["missed_ticks"])
        assert s["link"]["received"] > 5000 and s["link"]["rejected"] == 0
        assert s["transport_latency_us"]["p50"] is not None and s["transport_latency_us"]["p50"] > 0
        assert abs(s["clock_offset_us"]["estimate"]) < 1000.0  # same host, same clock
        trace = load_trace(out / f"{side}.npz")
        assert trace["t"][0] > 0 and np.all(np.diff(trace["t"]) > 0)


def test_clock_offset_of_a_shifted_station_is_measured(tmp_path):
    shift = 0.2375  # s, added to the remote station's clock
    code, summary = run_demo(demo_args(tmp_path, 17613, 3.0), extra_remote=["--clock-offset", str(shift)])
    assert code == 0, summary
    local_sees = summary["local"]["clock_offset_us"]
    remote_sees = summary["remote"]["clock_offset_us"]
    assert abs(local_sees["estimate"] - shift * 1e6) < 1000.0, local_sees
    assert abs(remote_sees["estimate"] + shift * 1e6) < 1000.0, remote_sees
    # offset-corrected one-way latency stays physical despite the skew
    assert 0 < summary["local"]["transport_latency_us"]["p50"] < 5000


def test_router_carries_the_pair(tmp_path):
    args = demo_args(tmp_path, 17615, 4.0)
    args.router = True
    code, summary = run_demo(args)
    assert code == 0, summary
    for side in ("local", "remote"):
        assert summary[side]["link"]["received"] > 2000, summary[side]["link"]


def test_bad_config_exits_2_naming_the_field(tmp_path):
    cfg = tmp_path / "station.toml"
    cfg.write_text("[station]\nrate_hz = -5\n")
    proc = subprocess.run([sys.executable, "-m", "local_station", "--station-config", str(cfg)],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 2
    assert "station.rate_hz" in proc.stderr


@pytest.mark.netns
@pytest.mark.skipif(netns_unavailable_reason() is not None, reason=str(netns_unavailable_reason()))
@pytest.mark.parametrize("router", [False, True], ids=["veth", "router-in-third-namespace"])
def test_two_hosts_in_network_namespaces(tmp_path, router):
    args = demo_args(tmp_path, 17621 if router else 17620, 5.0)
    args.hosts = "two"
    args.router = router
    code, summary = run_demo(args)
    assert code == 0, summary
    for side in ("local", "remote"):
        s = summary[side]
        assert s["link"]["received"] > 3000, s["link"]
        assert abs(s["clock_offset_us"]["estimate"]) < 1000.0
    local = load_trace(tmp_path / "local.npz")
    assert max_error(local, "e_l", 3.5, 5.0) < 0.1
    assert subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.count("tl1762") == 0
