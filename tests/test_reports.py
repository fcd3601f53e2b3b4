"""Reports and console tables: every generated Markdown table renders with its header's number
of cells (markdown-it-py), and console tables line their columns up (teleop.tools.tables)."""

from __future__ import annotations

from pathlib import Path

import pytest
from mdtables import source_cells, table_problems, tables
from teleop.shared.core.scenario import load_scenario
from teleop.tools.bench.report import render
from teleop.tools.demo import format_table
from teleop.tools.soak.report import build_report, report_markdown, soak_section
from teleop.tools.soak.thresholds import Thresholds
from teleop.tools.tables import markdown_escape, markdown_table, text_table

ROOT = Path(__file__).resolve().parents[1]


def test_text_table_gives_each_column_the_width_of_its_widest_cell():
    text = text_table(["", "local", "remote"],
                      [["ticks", "35000", "34000"], ["received / lost", "1800000 / 18000 / 1800 / 28453 / 1474", "3 / 4"]])  # fmt: skip
    head, short, long = text.splitlines()
    # right-aligned columns: every line ends its columns at the same offsets, and two spaces at least separate them
    assert head.endswith("local  remote") and short.endswith("35000   34000") and long.endswith("1474   3 / 4")
    assert len({len(head), len(short), len(long)}) == 1
    assert "1474  " in long and long.index("1800000") > len("received / lost")
    with pytest.raises(ValueError, match="3 cells"):
        text_table(["a", "b"], [["1", "2", "3"]])


def test_markdown_table_escapes_pipes_and_renders_as_written():
    text = markdown_table(["check", "result", "note"],
                          [["coordination_error_max", "pass", "max |e| 0.126 rad"], ["|e_l| rms", None, "a\nb"]])  # fmt: skip
    assert markdown_escape("|e|") == "\\|e\\|"
    assert table_problems(text) == []
    (table,) = tables(text)
    assert table["header"] == ["check", "result", "note"]
    assert [cells for _, cells in table["rows"]] == [["coordination_error_max", "pass", "max |e| 0.126 rad"],
                                                     ["|e_l| rms", "-", "a b"]]  # fmt: skip
    # the checker itself: an unescaped pipe is found, with the line it is on
    broken = "| check | note |\n|---|---|\n| coordination_error_max | max |e| 0.126 rad |\n"
    assert table_problems(broken) == [f"line 3: 4 cells, header has 2: {broken.splitlines()[2]}"]
    assert source_cells("| a \\| b | c |") == ["a \\| b", "c"]


@pytest.fixture(scope="module")
def soak_like_report() -> dict:
    """A soak report built from real station traces (8 s of teleop-sim on the jitter-loss profile)
    and daemon-like summaries: its notes hold ``max |e|``, ``|diff|`` and ``|e_l|`` rows."""
    from teleop.tools.sim import simulate

    trace, _ = simulate(load_scenario("soak-jitter-loss"), duration=8.0)

    def summary(lost: int) -> dict:
        return {
            "ticks": 8000, "missed_ticks": 3, "missed_fraction": 3 / 8000, "rate_hz": 1000.0,
            "lateness_us": {"p50": 1.0, "p99": 210.0, "p999": 700.0, "max": 990.0},
            "step_cost_us": {"p50": 150.0, "p99": 600.0, "max": 900.0},
            "transport_latency_us": {"p50": 230.0, "p99": 1012.0, "p999": 4700.0, "max": 48000.0},
            "added_latency_us": {"p50": 400.0, "p99": 1400.0, "p999": 2000.0, "max": 3000.0},
            "link": {"received": 8000 - lost, "lost": lost, "duplicates": 0, "reordered": 5000, "rejected": 0},
            "egress": {"pushed": 8000, "dropped": 400, "loss_rate": 0.05},
            "memory_mb": {"rss_start": 50.0, "rss_end": 54.0, "rss_max": 54.0},
            "cpu_percent": 30.0, "clock_offset_us": {"estimate": -8.0, "uncertainty": 188.0},
        }  # fmt: skip

    return build_report(profile="jitter-loss", duration_s=8.0, summaries={"local": summary(395), "remote": summary(405)},
                        traces={"local": trace, "remote": trace}, configured={"local_to_remote": 0.05, "remote_to_local": 0.05},
                        probe={"ticks": 8000, "missed_ticks": 2, "lateness_us": {"p50": 0.0, "p99": 254.0, "p999": 750.0, "max": 1000.0}},
                        th=Thresholds(), meta={"command": "teleop-soak --duration 8 | tee log"})  # fmt: skip


def test_soak_report_md_renders_every_table_row_with_its_header_cells(soak_like_report):
    text = report_markdown(soak_like_report)
    found = tables(text)
    assert [t["header"][0] for t in found] == ["check", "figure"]
    notes = " ".join(cells[2] for _, cells in found[0]["rows"])
    assert "max |e|" in notes and "|diff|" in notes  # the cells that used to cut the table
    labels = [cells[0] for _, cells in found[1]["rows"]]
    assert any(label.startswith("|e_l|") for label in labels) and any(label.startswith("|e_r|") for label in labels)
    assert table_problems(text) == []
    assert table_problems(soak_section(soak_like_report)) == []


@pytest.mark.parametrize(("name", "at_least"), [("docs/BENCHMARKS.md", 5), ("README.md", 1), ("docs/SECURITY.md", 1)])
def test_committed_markdown_renders_every_table_row_with_its_header_cells(name, at_least):
    committed = (ROOT / name).read_text()
    assert len(tables(committed)) >= at_least
    assert table_problems(committed) == []


def test_benchmarks_md_renders_every_table_row_with_its_header_cells():
    results = {
        "machine": {"cpu": "x86", "cores": 2, "kernel": "6.1", "loadavg": [0.1, 0.2, 0.3], "python": "3.11",
                    "packages": {"numpy": "2.0"}},
        "probe_before": {"lateness_us": {"p50": 1.0, "p99": 50.0, "max": 900.0}, "missed_ticks": 0},
        "laws": {"law2.torque": {"median": 12.3, "p99": 20.1, "p99_range": (19.0, 22.0), "runs": 5, "samples_per_run": 20000}},
        "sim": {"rtf_median": 12.0, "rtf_worst": 10.0, "runs": 3, "goal": 5, "rtf_stepping_only_median": 15.0,
                "wall_s": [3.0, 3.1]},
        "telemetry": {"step_us": {"off": {"p50": 1.0, "p99": 2.0}, "process": {"p50": 1.5, "p99": 3.0}},
                      "late_us": {"off": {"p99": 100.0}, "process": {"p99": 120.0}}, "command": "bench | grep p99"},
        "control": {"paper-law2": {"chatter_max_Nm": 0.31, "settled_max_abs_e_rad": 0.004}},
        "transport": {"seconds": 4, "ratio_to_udp": {"zenoh": {"p50": 2.1, "p99": 1.7}},
                      "variants": {name: {"rtt_us": {"n": 4000, "p50": 50.0, "p99": 90.0, "p999": 200.0, "max": 900.0},
                                          "sent": 4000, "lost": 0} for name in ("udp", "zenoh")}},
        "demo": {"duration_s": 10.0, "probe": {"lateness_us": {"p50": 1.0, "p99": 50.0}}, "lateness_p99_ratio_to_probe": 1.2,
                 "lateness_p99_us": 60.0, "missed_ticks": 0, "probe_missed_ticks": 0,
                 "stations": {"local": {"transport_latency_us": {"p50": 100.0, "p99": 300.0}}}},
    }  # fmt: skip
    text = render(results, command="python -m teleop.tools.bench", date="today", elapsed_s=10.0, soak_section=None)
    assert [t["header"][0] for t in tables(text)] == ["benchmark", "benchmark", "variant"]
    assert table_problems(text) == []
    assert "`bench | grep p99`" in " ".join(c[3] for _, c in tables(text)[1]["rows"])


def test_demo_console_table_lines_up_long_cells():
    side = {
        "ticks": 3_600_000, "rate_hz": 1000.0, "missed_ticks": 12,
        "lateness_us": {"p50": 1.0, "p99": 226.0, "max": 1000.0}, "step_cost_us": {"p50": 122.0, "p99": 394.0},
        "link": {"received": 3_420_018, "lost": 179_982, "duplicates": 0, "reordered": 2_428_453, "rejected": 1474},
        "transport_latency_us": {"p50": 232.0, "p99": 1012.0}, "emulated_delay_error_us": {"p99": 822.0},
        "clock_offset_us": {"estimate": -8.0, "uncertainty": 188.0},
    }  # fmt: skip
    lines = format_table({"local": side, "remote": {"error": "remote wrote no summary"}}).splitlines()
    assert len({len(line) for line in lines}) == 1  # the right-aligned last column ends on one offset
    row = next(line for line in lines if line.startswith("received"))
    assert "3420018 / 179982 / 0 / 2428453 / 1474  " in row and row.endswith("-")
