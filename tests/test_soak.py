"""teleop-soak: threshold evaluation (pure), profiles, thresholds files, and a short real soak."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from mdtables import table_problems, tables
from teleop.shared.config import ConfigError, load
from teleop.shared.core.scenario import load_scenario
from teleop.tools.soak.judging import evaluate
from teleop.tools.soak.report import build_report, sampled_growth
from teleop.tools.soak.thresholds import (
    Thresholds,
    configured_loss,
    known_profiles,
    load_thresholds,
    profile_path,
)

ROOT = Path(__file__).resolve().parents[1]
PROFILES = ("ideal", "paper", "jitter-loss", "bursty", "heavy")
TIMING_CHECKS = {"lateness_p99", "missed_ticks", "transport_latency_p99"}


# ------------------------------------------------------------------------------------------
# Threshold evaluation on synthetic reports (pure, fast)
# ------------------------------------------------------------------------------------------


def synthetic_report(**changes: object) -> dict:
    report = {
        "profile": "jitter-loss",
        "duration_s": 900.0,
        "lateness_us": {"p50": 2.0, "p99": 250.0, "p999": 600.0, "max": 900.0},
        "missed_fraction": 0.0012,
        "transport_latency_us": {"p50": 300.0, "p99": 800.0, "p999": 2000.0, "max": 5000.0},
        "loss": {"configured": {"local_to_remote": 0.05, "remote_to_local": 0.05},
                 "measured": {"receiver": {"local_to_remote": 0.052, "remote_to_local": 0.047}}},
        "memory": {"rss_growth_net_mb": 3.0, "rss_growth_after_warmup_net_mb": 1.0},
        "coordination_error_rad": {"rms": 0.05, "max": 0.14},
        "probe": {"lateness_us": {"p50": 1.0, "p99": 180.0}, "missed_fraction": 0.001},
        "exit_codes": {"local": 0, "remote": 0},
        "stations": {"local": {}, "remote": {}},
    }  # fmt: skip
    for key, value in changes.items():
        report[key] = value
    return report


def statuses(verdict: dict) -> dict[str, str]:
    return {c["name"]: c["status"] for c in verdict["checks"]}


def test_a_good_run_on_a_quiet_machine_passes_every_check():
    v = evaluate(synthetic_report(), Thresholds())
    assert v["passed"], v["failures"]
    assert v["machine_quiet"] is True
    assert set(statuses(v).values()) == {"pass"}
    # on a quiet machine the absolute 300 us allowance applies (1.5 x 180 = 270 < 300)
    late = next(c for c in v["checks"] if c["name"] == "lateness_p99")
    assert late["limit"] == 300.0 and "quiet" in late["note"]


def test_lateness_is_judged_relative_to_the_probe_on_a_busy_machine():
    busy = {"lateness_us": {"p50": 5.0, "p99": 2000.0}, "missed_fraction": 0.01}
    v = evaluate(synthetic_report(probe=busy, lateness_us={"p99": 2900.0}, missed_fraction=0.0105), Thresholds())
    s = statuses(v)
    assert s["lateness_p99"] == "pass" and s["missed_ticks"] == "pass"
    assert s["transport_latency_p99"] == "skipped"  # machine not quiet: reported, not judged
    assert v["machine_quiet"] is False and v["passed"]
    v = evaluate(synthetic_report(probe=busy, lateness_us={"p99": 3100.0}, missed_fraction=0.0125), Thresholds())
    assert statuses(v)["lateness_p99"] == "fail" and statuses(v)["missed_ticks"] == "fail"
    assert len(v["failures"]) == 2 and any("lateness" in f for f in v["failures"])


def test_transport_latency_fails_only_on_a_quiet_machine():
    slow = {"p50": 400.0, "p99": 1500.0}
    assert (
        statuses(evaluate(synthetic_report(transport_latency_us=slow), Thresholds()))["transport_latency_p99"] == "fail"
    )
    busy = {"lateness_us": {"p99": 900.0}, "missed_fraction": 0.001}
    v = evaluate(synthetic_report(transport_latency_us=slow, probe=busy, lateness_us={"p99": 1000.0}), Thresholds())
    assert statuses(v)["transport_latency_p99"] == "skipped" and "not quiet" in " ".join(c["note"] for c in v["checks"])


def test_loss_coordination_memory_and_daemon_failures_are_named():
    report = synthetic_report()
    report["loss"]["measured"]["receiver"]["remote_to_local"] = 0.065
    report["coordination_error_rad"] = {"rms": 0.1, "max": 0.5}
    report["memory"] = {"rss_growth_after_warmup_net_mb": 7.5}
    report["exit_codes"] = {"local": 0, "remote": 1}
    v = evaluate(report, Thresholds(coordination_max_rad={"jitter-loss": 0.3}))
    s = statuses(v)
    assert s["loss.remote_to_local"] == "fail" and s["loss.local_to_remote"] == "pass"
    assert s["coordination_error_max"] == "fail" and s["rss_growth"] == "fail" and s["daemon.remote"] == "fail"
    assert not v["passed"] and len(v["failures"]) == 4
    assert any("remote_to_local" in f and "0.0650" in f for f in v["failures"])


def test_memory_growth_is_not_judged_on_short_runs_and_missing_figures_fail():
    v = evaluate(synthetic_report(duration_s=20.0, memory={"rss_growth_net_mb": 9.0}), Thresholds())
    check = next(c for c in v["checks"] if c["name"] == "rss_growth")
    assert check["status"] == "skipped" and "20 s" in check["note"]
    v = evaluate(synthetic_report(probe=None), Thresholds())
    assert statuses(v)["lateness_p99"] == "fail" and statuses(v)["missed_ticks"] == "fail"


def test_build_report_combines_the_stations_as_the_worse_one():
    def summary(p99: float, missed: int, lost: int) -> dict:
        return {
            "ticks": 20000, "missed_ticks": missed, "rate_hz": 1000.0,
            "lateness_us": {"p50": 1.0, "p99": p99, "p999": 2 * p99, "max": 4 * p99},
            "step_cost_us": {"p50": 50.0, "p99": 100.0, "max": 300.0},
            "transport_latency_us": {"p50": 300.0, "p99": p99 * 3, "p999": 1.0, "max": 2.0},
            "added_latency_us": {"p50": 500.0, "p99": 900.0, "p999": 1.0, "max": 2.0},
            "link": {"received": 19000 - lost, "lost": lost, "duplicates": 0, "reordered": 7, "rejected": 0},
            "egress": {"pushed": 20000, "dropped": 1000, "loss_rate": 0.05},
            "memory_mb": {"rss_start": 50.0, "rss_end": 54.0, "rss_max": 54.0},
            "cpu_percent": 30.0, "clock_offset_us": {"estimate": 3.0, "uncertainty": 100.0},
        }  # fmt: skip

    summaries = {"local": summary(200.0, 10, 950), "remote": summary(260.0, 4, 1050)}
    probe = {"ticks": 20000, "missed_ticks": 5, "lateness_us": {"p50": 1.0, "p99": 220.0}}
    resources = [{"t": float(t), "local_rss_mb": 50.0 + 0.001 * t, "remote_rss_mb": 52.0} for t in range(0, 30)]
    report = build_report(profile="jitter-loss", duration_s=30.0, summaries=summaries, traces={}, probe=probe,
                          configured={"local_to_remote": 0.05, "remote_to_local": 0.05},
                          th=Thresholds(rss_warmup_s=5.0), resources=resources)  # fmt: skip
    assert report["lateness_us"]["p99"] == 260.0 and report["missed_ticks"] == 10
    assert report["transport_latency_us"]["p99"] == 780.0
    assert report["loss"]["measured"]["receiver"]["remote_to_local"] == pytest.approx(950 / 19000)
    assert report["loss"]["measured"]["receiver"]["local_to_remote"] == pytest.approx(1050 / 19000)
    assert report["loss"]["measured"]["egress"]["local_to_remote"] == 0.05
    assert report["reordered"] == 14
    assert report["stations"]["local"]["memory"]["rss_growth_mb"] == 4.0
    assert report["coordination_error_rad"]["max"] is None  # no traces given
    assert "coordination_error_max" in {c["name"] for c in report["checks"]}
    assert not report["passed"]  # no traces: the coordination check fails, and says so
    growth = report["stations"]["local"]["memory"]
    assert growth["rss_growth_after_warmup_mb"] == pytest.approx(0.014)  # t = 5 ... 19 (the last tick at 20 s)
    assert growth["rss_slope_mb_per_h"] == pytest.approx(3.6)


def test_sampled_growth_subtracts_the_tick_ring_pages():
    rows = [{"t": float(t), "local_rss_mb": 40.0 + t * 16 * 1000 / 2**20} for t in range(0, 200)]
    g = sampled_growth(rows, "local", warmup_s=60.0, end_s=200.0, rate_hz=1000.0)
    assert g["rss_growth_after_warmup_net_mb"] == pytest.approx(0.0, abs=1e-9)
    assert g["rss_growth_after_warmup_mb"] == pytest.approx(139 * 16 * 1000 / 2**20)  # t = 60 ... 199


# ------------------------------------------------------------------------------------------
# Profiles and thresholds files
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", PROFILES)
def test_profiles_are_law2_pymunk_scenarios_with_a_cycling_contact_script(name):
    sc = load_scenario(str(profile_path(name)))
    assert sc.law == "law2" and sc.remote.physics == "pymunk"
    assert sc.wall is not None and sc.wall.x == 0.25
    assert sc.operator.script.repeat_period == 30.0
    assert any(q == (0.0, 1.0) for _, q in sc.operator.script.points)  # the contact set-point
    assert sc.operator.script(2.0 + 30.0 * 100 + 8.0) == (0.0, 1.0)  # still cycling after 100 cycles


def test_profiles_expected_loss():
    assert set(PROFILES) <= set(known_profiles())
    assert configured_loss(profile_path("ideal")) == {"local_to_remote": 0.0, "remote_to_local": 0.0}
    assert configured_loss(profile_path("paper")) == {"local_to_remote": 0.0, "remote_to_local": 0.0}
    assert configured_loss(profile_path("jitter-loss"))["local_to_remote"] == pytest.approx(0.05)
    assert configured_loss(profile_path("bursty"))["remote_to_local"] == pytest.approx(0.01 / 0.21)
    assert configured_loss(profile_path("heavy"))["local_to_remote"] == pytest.approx(0.20)


def test_default_thresholds_and_an_override_file(tmp_path):
    th = load_thresholds()
    assert th.lateness_p99_ratio == 1.5 and th.loss_abs_error == 0.01 and th.rss_growth_mb == 5.0
    assert set(PROFILES) <= set(th.coordination_max_rad)
    override = tmp_path / "t.toml"
    override.write_text("[loss]\nmax_abs_error = 0.02\n[coordination_error.max_rad]\nheavy = 0.9\n")
    th2 = load_thresholds(override)
    assert th2.loss_abs_error == 0.02 and th2.coordination_bound("heavy") == 0.9
    assert th2.coordination_bound("ideal") == th.coordination_bound("ideal") and th2.lateness_p99_ratio == 1.5
    with pytest.raises(ConfigError, match="lateness"):
        load(Thresholds, {"lateness": {"p99_ratio": 2.0}}, "")


def test_help_shows_what_is_required_and_every_default(capsys):
    from teleop.tools.soak.run import main

    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "teleop-soak [-h] [--version] (--duration S | --report-from DIR)" in text  # one of them is required
    assert "(required)" not in text and "--probe" not in text
    for default in (
        "(default jitter-loss)",
        "(default one)",
        "(default out/soak)",
        "(default 7650, or a free one",
        "(default: a fresh name per run)",
        "(default 1 up to 120 s, else 10)",
        "(default: that file alone)",
    ):
        assert default in text, default  # fmt: skip
    for argv in ([], ["--duration", "5", "--report-from", "x"]):  # argparse: the usage, then one line
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2, argv
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert err.startswith("teleop-soak: error: ") and "--duration" in err, (argv, err)
    for argv in (["--duration", "0"], ["--duration", "nan"]):  # a bad value: one line
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("teleop-soak: ") and "--duration" in err[0], (argv, err)


@pytest.mark.multiprocess
def test_unknown_profile_is_a_usage_error(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "teleop.tools.soak", "--duration", "1", "--profile", "nope", "--out",
                           str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 2 and "unknown profile" in proc.stderr and "jitter-loss" in proc.stderr


# ------------------------------------------------------------------------------------------
# A short real soak (two daemons + probe process), through the CLI
# ------------------------------------------------------------------------------------------

SOAK_SECONDS = 8.0  # s: past the coordination warm-up (5 s), >= 8000 samples a direction for the loss figure
PROGRESS_EVERY = 3.0  # s: --progress-every, so that the short soak logs its progress lines too


@pytest.fixture(scope="module")
def short_soak(tmp_path_factory):
    out = tmp_path_factory.mktemp("soak")
    proc = subprocess.run(
        [sys.executable, "-m", "teleop.tools.soak", "--duration", str(SOAK_SECONDS), "--profile", "jitter-loss",
         "--progress-every", str(PROGRESS_EVERY), "--out", str(out)],  # its own session; its default port, or a
        # free one when that is taken
        cwd=ROOT, capture_output=True, text=True, timeout=SOAK_SECONDS + 90,
    )  # fmt: skip
    return out, proc


@pytest.mark.timing
@pytest.mark.long  # a soak (a pair and a probe, ~14 s): make test-long, which CI runs
@pytest.mark.soak
@pytest.mark.multiprocess
@pytest.mark.timeout(180)
def test_short_soak_writes_a_complete_report(short_soak):
    out, proc = short_soak
    assert (out / "report.json").exists(), proc.stdout + proc.stderr
    report = json.loads((out / "report.json").read_text())
    for key in (
        "duration_s",
        "profile",
        "lateness_us",
        "missed_ticks",
        "transport_latency_us",
        "added_latency_us",
        "loss",
        "reordered",
        "duplicates",
        "rejected",
        "coordination_error_rad",
        "memory",
        "cpu_percent",
        "clock_offset_us",
        "probe",
        "thresholds",
        "failures",
        "passed",
        "stations",
        "checks",
    ):
        assert key in report, key  # fmt: skip
    assert report["profile"] == "jitter-loss" and report["duration_s"] == SOAK_SECONDS
    for key in ("p50", "p99", "p999", "max"):
        assert report["lateness_us"][key] is not None and report["transport_latency_us"][key] is not None
    assert set(report["added_latency_us"]) >= {"p50", "p99"}
    assert {"rms", "max"} <= set(report["coordination_error_rad"])
    assert {"rss_start_mb", "rss_end_mb", "rss_growth_mb"} <= set(report["memory"])
    assert set(report["probe"]["lateness_us"]) >= {"p50", "p99"} and "missed_fraction" in report["probe"]
    for side in ("local", "remote"):
        st = report["stations"][side]
        assert "error" not in st, st
        # the 1 kHz grid over the whole soak: every deadline either ticked or counted as missed (how
        # many ran is what the VM gave: 85 % once in CI under a stall; the figure is make soak's)
        deadlines = st["ticks"] + st["missed_ticks"]
        assert st["ticks"] > 0 and abs(deadlines - SOAK_SECONDS * 1000) <= 0.01 * SOAK_SECONDS * 1000, st
        assert {"rss_start_mb", "rss_end_mb", "rss_growth_mb"} <= set(st["memory"])
        assert report["cpu_percent"][side] is not None
        assert report["clock_offset_us"][side]["estimate"] is not None
    # the profile reorders (fifo = false, 20 +- 10 ms jitter)
    assert report["reordered"] > 1000 and report["rejected"] == 0
    # measured loss (receiver and egress) within 0.01 of the configured 5 % each way
    loss = report["loss"]
    for direction in ("local_to_remote", "remote_to_local"):
        assert loss["configured"][direction] == pytest.approx(0.05)
        assert abs(loss["measured"]["receiver"][direction] - 0.05) <= 0.01, loss
        assert abs(loss["measured"]["egress"][direction] - 0.05) <= 0.01, loss
    # timing thresholds: judged against the probe (not asserted to pass on a noisy VM)
    checks = {c["name"]: c for c in report["checks"]}
    assert "probe" in checks["lateness_p99"]["note"] and checks["lateness_p99"]["limit"] is not None
    assert "probe" in checks["missed_ticks"]["note"]
    assert checks["transport_latency_p99"]["status"] in ("pass", "fail", "skipped")
    assert checks["rss_growth"]["status"] == "skipped"  # a short soak < 600 s, and the report says so
    # everything that is not a timing figure holds
    assert {n for n, c in checks.items() if c["status"] == "fail"} <= TIMING_CHECKS, report["failures"]
    assert report["coordination_error_rad"]["max"] < report["thresholds"]["coordination_bound_rad"]
    # the exit status follows the verdict
    assert proc.returncode == (0 if report["passed"] else 1), proc.stdout + proc.stderr
    assert report["passed"] == (not report["failures"])
    for name in ("report.md", "latency.png", "loss.png", "coordination.png", "memory.png", "resources.csv"):
        assert (out / name).exists(), name
    markdown = (out / "report.md").read_text()
    assert ("PASSED" if report["passed"] else "FAILED") in markdown
    # the generated report renders as written: every table row keeps its header's cells (max |e|, |e_l|, ...)
    assert len(tables(markdown)) == 2 and table_problems(markdown) == []
    # the console names every file the soak wrote
    for name in ("report.json", "report.md", "resources.csv", "probe.json", "local.npz", "remote.npz"):
        assert name in proc.stdout, name


@pytest.mark.timing
@pytest.mark.long  # a soak (a pair and a probe, ~14 s): make test-long, which CI runs
@pytest.mark.soak
@pytest.mark.multiprocess
def test_a_soak_report_can_be_rebuilt_with_other_thresholds(short_soak, tmp_path):
    out, _ = short_soak
    strict = tmp_path / "strict.toml"
    strict.write_text("[coordination_error.max_rad]\njitter-loss = 0.001\n")
    proc = subprocess.run([sys.executable, "-m", "teleop.tools.soak", "--report-from", str(out), "--thresholds", str(strict)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 1, proc.stdout + proc.stderr
    report = json.loads((out / "report.json").read_text())
    assert any("coordination" in f for f in report["failures"])
    assert report["loss"]["configured"] == {"local_to_remote": 0.05, "remote_to_local": 0.05}


def test_loss_estimate_spread_grows_with_bursts():
    from teleop.tools.soak.thresholds import loss_estimate_sd, loss_models

    bern = loss_models(profile_path("jitter-loss"))["local_to_remote"]
    assert loss_estimate_sd(bern, 20000) == pytest.approx((0.05 * 0.95 / 20000) ** 0.5)
    ge = loss_models(profile_path("bursty"))["local_to_remote"]
    r = 1 - 0.01 - 0.2
    assert loss_estimate_sd(ge, 20000) == pytest.approx((0.0476 * 0.9524 / 20000 * (1 + r) / (1 - r)) ** 0.5, rel=1e-2)
    assert loss_estimate_sd(loss_models(profile_path("ideal"))["remote_to_local"], 1000) == 0.0
    assert loss_estimate_sd(bern, 0) is None


@pytest.mark.timing
@pytest.mark.long  # a soak (a pair and a probe, ~14 s): make test-long, which CI runs
@pytest.mark.soak
@pytest.mark.multiprocess
@pytest.mark.timeout(180)
def test_the_soak_logs_progress_lines_when_stdout_is_not_a_terminal(short_soak):
    """Every --progress-every (10 s by default, PROGRESS_EVERY here) a line with both stations' mode and
    rate, read from their status lines."""
    from teleop.shared.side import SIDES

    out, proc = short_soak
    lines = [line for line in proc.stdout.splitlines() if line.startswith("teleop-soak [")]
    assert len(lines) >= 1, proc.stdout[-2000:]
    assert all(f"| {side} " in lines[0] for side in SIDES) and " Hz" in lines[0] and "MiB" in lines[0], lines[0]
    for side in SIDES:
        summary = json.loads((out / f"{side}.summary.json").read_text())
        assert summary["realtime"]["requested"] is None  # not asked for: nothing applied
        assert summary["status_published"] >= SOAK_SECONDS - 2
