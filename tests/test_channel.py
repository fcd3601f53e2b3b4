"""Tests for shared/protocol/channel.py: delay profiles, loss models, the delay line, config parsing."""

from __future__ import annotations

import math
import random
import statistics
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from teleop.shared.config import ConfigError
from teleop.shared.protocol.channel import DelayLine, Released, channel_from_config
from teleop.shared.protocol.delay import ConstantDelay, JitterDelay, SinusoidDelay, TraceDelay
from teleop.shared.protocol.loss import BernoulliLoss, GilbertElliottLoss, NoLoss

RNG = random.Random(0)


# ----------------------------------------------------------------------------- profiles


def test_constant_delay() -> None:
    p = ConstantDelay(0.02)
    assert all(p.delay(t, RNG) == 0.02 for t in (0.0, 1.5, 1e6))
    assert p.describe() == {"kind": "constant", "seconds": 0.02}
    with pytest.raises(ConfigError) as err:
        ConstantDelay(-0.1)
    assert err.value.field == "seconds"


@pytest.mark.parametrize("t", [0.0, 0.3, 1.0, 2.7, 10.0])
def test_paper_profiles(t: float) -> None:
    t_l = 0.5 + 0.02 * math.sin(3 * t) + 0.03 * math.sin(4 * t)
    t_r = 0.51 + 0.1 * math.sin(2 * t)
    assert SinusoidDelay.paper_T_l().delay(t, RNG) == pytest.approx(t_l, abs=1e-15)
    assert SinusoidDelay.paper_T_r().delay(t, RNG) == pytest.approx(t_r, abs=1e-15)


def test_sinusoid_general_and_clamp() -> None:
    p = SinusoidDelay(0.1, ((0.05, 2.0, 0.5),))
    assert p.delay(1.0, RNG) == pytest.approx(0.1 + 0.05 * math.sin(2.5))
    dip = SinusoidDelay(0.01, ((0.1, 1.0, 0.0),))
    t_min = 3 * math.pi / 2  # sin = -1 -> 0.01 - 0.1 < 0
    assert dip.delay(t_min, RNG) == 0.0
    assert min(dip.delay(0.01 * k, RNG) for k in range(1000)) == 0.0
    assert p.describe() == {"kind": "sinusoid", "offset": 0.1, "terms": [[0.05, 2.0, 0.5]]}
    with pytest.raises(ConfigError):
        SinusoidDelay(0.1, ((0.1, math.nan, 0.0),))


def test_uniform_jitter_statistics() -> None:
    rng = random.Random(1)
    p = JitterDelay(ConstantDelay(0.1), "uniform", 0.01)
    xs = [p.delay(0.0, rng) for _ in range(20000)]
    assert statistics.fmean(xs) == pytest.approx(0.1, abs=2e-4)
    # U(-s, s) has standard deviation s / sqrt(3)
    assert statistics.pstdev(xs) == pytest.approx(0.01 / math.sqrt(3), rel=0.03)
    assert 0.09 <= min(xs) and max(xs) <= 0.11


def test_normal_jitter_statistics_and_clamp() -> None:
    rng = random.Random(2)
    p = JitterDelay(ConstantDelay(0.1), "normal", 0.01)
    xs = [p.delay(0.0, rng) for _ in range(20000)]
    assert statistics.fmean(xs) == pytest.approx(0.1, abs=3e-4)
    assert statistics.pstdev(xs) == pytest.approx(0.01, rel=0.03)
    near_zero = JitterDelay(ConstantDelay(0.0), "normal", 0.01)
    ys = [near_zero.delay(0.0, rng) for _ in range(20000)]
    assert min(ys) == 0.0
    assert 0.4 < sum(y == 0.0 for y in ys) / len(ys) < 0.6


def test_jitter_validation() -> None:
    with pytest.raises(ConfigError):
        JitterDelay(ConstantDelay(0.1), "cauchy", 0.01)  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        JitterDelay(ConstantDelay(0.1), "uniform", -0.01)


def test_trace_interpolation_and_hold() -> None:
    p = TraceDelay((0.0, 1.0, 3.0), (0.1, 0.3, 0.2))
    assert p.delay(-5.0, RNG) == 0.1
    assert p.delay(0.0, RNG) == 0.1
    assert p.delay(0.5, RNG) == pytest.approx(0.2)
    assert p.delay(1.0, RNG) == pytest.approx(0.3)
    assert p.delay(2.0, RNG) == pytest.approx(0.25)
    assert p.delay(3.0, RNG) == 0.2
    assert p.delay(100.0, RNG) == 0.2
    step = TraceDelay((0.0, 1.0, 1.0, 2.0), (0.1, 0.1, 0.5, 0.5))
    assert step.delay(0.999, RNG) == pytest.approx(0.1)
    assert step.delay(1.0, RNG) == 0.5


def test_trace_from_csv_and_whitespace(tmp_path: Path) -> None:
    csv = tmp_path / "d.csv"
    csv.write_text("# recorded trace\nt_s,delay_s\n0.0, 0.1\n\n1.0,0.3  # peak\n2.0,0.1\n")
    p = TraceDelay.from_file(csv)
    assert p.times == (0.0, 1.0, 2.0)
    assert p.delays == (0.1, 0.3, 0.1)
    assert p.delay(1.5, RNG) == pytest.approx(0.2)
    assert p.describe()["source"] == str(csv)
    txt = tmp_path / "d.txt"
    txt.write_text("0 0.05\n0.5\t0.07\n")
    assert TraceDelay.from_file(txt).delay(0.25, RNG) == pytest.approx(0.06)


def test_trace_from_npz(tmp_path: Path) -> None:
    f = tmp_path / "d.npz"
    np.savez(f, t=np.array([0.0, 2.0]), delay=np.array([0.2, 0.4]))
    assert TraceDelay.from_file(f).delay(1.0, RNG) == pytest.approx(0.3)
    bad = tmp_path / "bad.npz"
    np.savez(bad, t=np.array([0.0, 1.0, 2.0]), delay=np.array([0.2, -0.1, 0.3]))
    with pytest.raises(ConfigError) as err:
        TraceDelay.from_file(bad)
    assert err.value.field == f"{bad}:[1]"
    missing = tmp_path / "missing.npz"
    np.savez(missing, t=np.array([0.0]))
    with pytest.raises(ConfigError, match="delay"):
        TraceDelay.from_file(missing)


@pytest.mark.parametrize(
    ("content", "line", "reason"),
    [
        ("0,0.1\n1,-0.2\n", 2, ">= 0"),
        ("0,0.1\n# c\n2,0.1\n1,0.1\n", 4, "non-decreasing"),
        ("0,0.1\n1,nan\n", 2, "finite"),
        ("0,0.1\n1,0.1,7\n", 2, "2 columns"),
        ("0,0.1\n1,abc\n", 2, "not a number"),
        ("t,delay\nfoo,bar\n", 2, "not a number"),
    ],
)
def test_trace_bad_files(tmp_path: Path, content: str, line: int, reason: str) -> None:
    f = tmp_path / "bad.csv"
    f.write_text(content)
    with pytest.raises(ConfigError, match=reason) as err:
        TraceDelay.from_file(f)
    assert err.value.field == f"{f}:{line}"


def test_trace_empty_and_missing_file(tmp_path: Path) -> None:
    empty = tmp_path / "empty.csv"
    empty.write_text("# nothing\n\n")
    with pytest.raises(ConfigError, match="no data"):
        TraceDelay.from_file(empty)
    with pytest.raises(ConfigError, match="cannot read"):
        TraceDelay.from_file(tmp_path / "nope.csv")


# ----------------------------------------------------------------------------- loss


def test_no_loss() -> None:
    line = DelayLine(ConstantDelay(0.0), NoLoss(), seed=0)
    assert all(line.push(i * 1e-3, i) for i in range(1000))
    assert NoLoss().expected_loss == 0.0


def test_bernoulli_measured_loss() -> None:
    line = DelayLine(ConstantDelay(0.01), BernoulliLoss(0.05), seed=3)
    n = 100_000
    delivered = sum(line.push(i * 1e-3, None) for i in range(n))
    assert line.stats.pushed == n
    assert line.stats.dropped == n - delivered
    assert abs(line.stats.loss_rate - 0.05) < 0.01
    with pytest.raises(ConfigError):
        BernoulliLoss(1.5)


def _bursts(drops: list[bool]) -> list[int]:
    out: list[int] = []
    run = 0
    for d in drops:
        if d:
            run += 1
        elif run:
            out.append(run)
            run = 0
    if run:
        out.append(run)
    return out


def test_gilbert_elliott_long_run_and_burstiness() -> None:
    ge = GilbertElliottLoss(p_good_to_bad=0.01, p_bad_to_good=0.2)
    assert ge.expected_loss == pytest.approx(0.01 / 0.21)
    rng = random.Random(4)
    drops = [ge.drop(rng) for _ in range(100_000)]
    assert abs(sum(drops) / len(drops) - ge.expected_loss) < 0.01
    bursts = _bursts(drops)
    assert statistics.fmean(bursts) > 1 / 0.2 * 0.8
    # Bernoulli at the same rate is far less bursty
    brng = random.Random(5)
    b = [brng.random() < ge.expected_loss for _ in range(100_000)]
    assert statistics.fmean(_bursts(b)) < 1.2


def test_gilbert_elliott_partial_losses_and_degenerate() -> None:
    ge = GilbertElliottLoss(0.05, 0.1, loss_good=0.02, loss_bad=0.5)
    pi_bad = 0.05 / 0.15
    assert ge.expected_loss == pytest.approx((1 - pi_bad) * 0.02 + pi_bad * 0.5)
    rng = random.Random(6)
    rate = sum(ge.drop(rng) for _ in range(100_000)) / 100_000
    assert abs(rate - ge.expected_loss) < 0.01
    stuck = GilbertElliottLoss(0.0, 0.0, loss_good=0.1, loss_bad=0.9)
    assert stuck.expected_loss == pytest.approx(0.1)
    assert ge.describe()["kind"] == "gilbert_elliott"
    with pytest.raises(ConfigError) as err:
        GilbertElliottLoss(0.1, -0.1)
    assert err.value.field == "p_bad_to_good"


# ----------------------------------------------------------------------------- delay line


def test_release_timing_and_order() -> None:
    line = DelayLine(ConstantDelay(0.5), seed=0)
    assert line.push(0.0, "a")
    assert line.push(0.1, "b")
    assert line.pop_ready(0.49) == []
    out = line.pop_ready(0.5)
    assert out == [Released(0.5, 0.0, 0.5, "a")]
    assert len(line) == 1 and line.stats.pending == 1
    (r,) = line.pop_ready(10.0)
    assert r.message == "b" and r.release_time == pytest.approx(0.6)
    assert line.stats.released == 2 and line.stats.pending == 0
    assert line.stats.delay_max == 0.5 and line.stats.delay_mean == pytest.approx(0.5)
    assert len(line) == 0


def _run(line: DelayLine, n: int = 5000, dt: float = 1e-3) -> list[Released]:
    out: list[Released] = []
    for i in range(n):
        t = i * dt
        line.push(t, i)
        out.extend(line.pop_ready(t))
    out.extend(line.pop_ready(math.inf))
    return out


def test_jitter_without_fifo_reorders_and_is_counted() -> None:
    line = DelayLine(JitterDelay(ConstantDelay(0.05), "uniform", 0.02), seed=7)
    out = _run(line)
    assert len(out) == 5000
    releases = [r.release_time for r in out]
    assert releases == sorted(releases)
    sent_max = -math.inf
    reorders = 0
    for r in out:
        if r.sent_time < sent_max:
            reorders += 1
        sent_max = max(sent_max, r.sent_time)
    assert reorders > 100
    assert line.stats.reordered == reorders


def test_fifo_never_reorders() -> None:
    line = DelayLine(JitterDelay(ConstantDelay(0.05), "uniform", 0.02), seed=7, fifo=True)
    out = _run(line)
    assert [r.message for r in out] == list(range(5000))
    assert line.stats.reordered == 0
    for r in out:
        assert r.applied_delay >= 0.03 - 1e-12
        assert r.release_time == pytest.approx(r.sent_time + r.applied_delay)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    spread=st.floats(0.0, 0.2),
    dup=st.floats(0.0, 1.0),
    sends=st.lists(st.floats(0.0, 0.01), min_size=1, max_size=60),
)
def test_fifo_property(seed: int, spread: float, dup: float, sends: list[float]) -> None:
    line = DelayLine(
        JitterDelay(SinusoidDelay.paper_T_r(), "normal", spread),
        BernoulliLoss(0.1),
        seed=seed,
        duplicate=dup,
        fifo=True,
    )
    t = 0.0
    out: list[Released] = []
    for i, dt in enumerate(sends):
        t += dt
        line.push(t, i)
        out.extend(line.pop_ready(t))
    out.extend(line.pop_ready(math.inf))
    msgs = [r.message for r in out]
    assert msgs == sorted(msgs)
    assert all(r.release_time >= r.sent_time for r in out)
    s = line.stats
    assert s.released == s.pushed - s.dropped + s.duplicated == len(out)
    assert s.reordered == 0 and s.pending == 0


def test_duplicates_counted_and_rate() -> None:
    line = DelayLine(
        JitterDelay(ConstantDelay(0.05), "uniform", 0.02),
        BernoulliLoss(0.1),
        seed=8,
        duplicate=0.1,
    )
    out = _run(line, n=20000)
    s = line.stats
    delivered = s.pushed - s.dropped
    assert abs(s.duplicated / delivered - 0.1) < 0.01
    assert s.released == len(out) == delivered + s.duplicated
    counts: dict[int, int] = {}
    for r in out:
        counts[r.message] = counts.get(r.message, 0) + 1
    assert sum(c == 2 for c in counts.values()) == s.duplicated
    assert max(counts.values()) == 2
    # a duplicate gets its own delay draw
    pairs: dict[int, list[float]] = {}
    for r in out:
        pairs.setdefault(r.message, []).append(r.applied_delay)
    assert any(len(v) == 2 and v[0] != v[1] for v in pairs.values())


def _sequence(seed: int) -> list[tuple[float, float, float, Any]]:
    line = DelayLine(
        JitterDelay(SinusoidDelay.paper_T_l(), "normal", 0.01),
        GilbertElliottLoss(0.02, 0.3),
        seed=seed,
        duplicate=0.05,
    )
    return [tuple(r) for r in _run(line, n=3000)]


def test_determinism() -> None:
    a = _sequence(42)
    assert a == _sequence(42)
    assert a != _sequence(43)


def test_loss_pattern_independent_of_profile() -> None:
    lines = [DelayLine(p, BernoulliLoss(0.3), seed=9) for p in (ConstantDelay(0.0), SinusoidDelay.paper_T_l())]
    pats = [[line.push(i * 1e-3, i) for i in range(2000)] for line in lines]
    assert pats[0] == pats[1]


def test_delay_line_validation() -> None:
    with pytest.raises(ValueError):
        DelayLine(ConstantDelay(0.0), seed=0, duplicate=1.5)
    with pytest.raises(TypeError):
        DelayLine(ConstantDelay(0.0), seed=1.5)  # type: ignore[arg-type]
    line = DelayLine(ConstantDelay(0.0), seed=0)
    with pytest.raises(ValueError):
        line.push(math.nan, b"")


# ----------------------------------------------------------------------------- config

W = "channel.local_to_remote"


def test_config_full_example() -> None:
    table = {
        "delay": {"kind": "sinusoid", "offset": 0.5, "terms": [[0.02, 3.0, 0.0], [0.03, 4.0, 0.0]]},
        "jitter": {"distribution": "uniform", "spread": 0.01},
        "loss": {"kind": "bernoulli", "p": 0.05},
        "duplicate": 0.0,
        "fifo": False,
    }
    line = channel_from_config(table, W, seed=1)
    assert isinstance(line.profile, JitterDelay)
    assert line.profile.base == SinusoidDelay.paper_T_l()
    assert line.loss == BernoulliLoss(0.05)
    d = line.describe()
    assert d["delay"]["kind"] == "jitter" and d["loss"] == {"kind": "bernoulli", "p": 0.05}
    assert d["seed"] == 1 and d["fifo"] is False


def test_config_kinds() -> None:
    def build(delay: dict[str, Any], **extra: Any) -> DelayLine:
        return channel_from_config({"delay": delay, **extra}, W, seed=0)

    assert build({"kind": "constant", "seconds": 0.02}).profile == ConstantDelay(0.02)
    assert build({"kind": "paper_T_l"}).profile == SinusoidDelay.paper_T_l()
    assert build({"kind": "paper_T_r"}).profile == SinusoidDelay.paper_T_r()
    line = build(
        {"kind": "constant", "seconds": 0.0},
        loss={"kind": "gilbert_elliott", "p_good_to_bad": 0.01, "p_bad_to_good": 0.5},
        duplicate=0.2,
        fifo=True,
    )
    assert line.loss == GilbertElliottLoss(0.01, 0.5, 0.0, 1.0)
    assert line.duplicate == 0.2 and line.fifo
    assert isinstance(build({"kind": "constant", "seconds": 0}, loss={"kind": "none"}).loss, NoLoss)


def test_config_trace_relative_to_base_dir(tmp_path: Path) -> None:
    (tmp_path / "x.csv").write_text("0,0.1\n1,0.2\n")
    line = channel_from_config({"delay": {"kind": "trace", "path": "x.csv"}}, W, seed=0, base_dir=tmp_path)
    assert line.profile.delay(0.5, RNG) == pytest.approx(0.15)
    (tmp_path / "bad.csv").write_text("0,0.1\n1,-0.2\n")
    with pytest.raises(ConfigError) as err:
        channel_from_config({"delay": {"kind": "trace", "path": "bad.csv"}}, W, seed=0, base_dir=tmp_path)
    assert err.value.field == f"{W}.delay.path"
    assert "bad.csv:2" in err.value.reason


CONST = {"kind": "constant", "seconds": 0.01}


@pytest.mark.parametrize(
    ("table", "field", "reason"),
    [
        ({"delay": CONST, "loss": {"kind": "bernoulli", "p": 1.2}}, f"{W}.loss.p", "<= 1"),
        ({"delay": CONST, "loss": {"kind": "bernoulli", "p": -0.1}}, f"{W}.loss.p", ">= 0"),
        ({"delay": CONST, "loss": {"kind": "bursty"}}, f"{W}.loss.kind", "gilbert_elliott"),
        (
            {"delay": CONST, "loss": {"kind": "gilbert_elliott", "p_good_to_bad": 0.1}},
            f"{W}.loss.p_bad_to_good",
            "missing",
        ),
        (
            {
                "delay": CONST,
                "loss": {
                    "kind": "gilbert_elliott",
                    "p_good_to_bad": 0.1,
                    "p_bad_to_good": 0.1,
                    "loss_bad": 2,
                },
            },
            f"{W}.loss.loss_bad",
            "<= 1",
        ),
        ({"delay": CONST, "loss": {"kind": "none", "p": 0.1}}, f"{W}.loss.p", "unknown"),
        ({"delay": {"kind": "constant", "seconds": -1}}, f"{W}.delay.seconds", ">= 0"),
        ({"delay": {"kind": "constant", "seconds": "fast"}}, f"{W}.delay.seconds", "number"),
        ({"delay": {"kind": "wavy"}}, f"{W}.delay.kind", "paper_T_l"),
        ({"delay": {"seconds": 0.1}}, f"{W}.delay.kind", "missing"),
        ({}, f"{W}.delay", "missing"),
        ({"delay": 0.1}, f"{W}.delay", "table"),
        (
            {"delay": {"kind": "sinusoid", "offset": 0.5, "terms": [[0.1, 2.0]]}},
            f"{W}.delay.terms[0]",
            "amplitude",
        ),
        (
            {"delay": {"kind": "sinusoid", "offset": 0.5, "terms": [[0.1, "x", 0.0]]}},
            f"{W}.delay.terms[0].omega",
            "number",
        ),
        ({"delay": {"kind": "sinusoid", "offset": -0.5}}, f"{W}.delay.offset", ">= 0"),
        ({"delay": {"kind": "paper_T_l", "offset": 0.1}}, f"{W}.delay.offset", "unknown"),
        (
            {"delay": {"kind": "trace", "path": "/nonexistent/x.csv"}},
            f"{W}.delay.path",
            "cannot read",
        ),
        (
            {"delay": CONST, "jitter": {"distribution": "cauchy", "spread": 0.1}},
            f"{W}.jitter.distribution",
            "uniform",
        ),
        (
            {"delay": CONST, "jitter": {"distribution": "normal", "spread": -0.1}},
            f"{W}.jitter.spread",
            ">= 0",
        ),
        ({"delay": CONST, "jitter": {"distribution": "normal"}}, f"{W}.jitter.spread", "missing"),
        ({"delay": CONST, "duplicate": 1.5}, f"{W}.duplicate", "<= 1"),
        ({"delay": CONST, "fifo": "yes"}, f"{W}.fifo", "true or false"),
        ({"delay": CONST, "latency": 3}, f"{W}.latency", "unknown"),
    ],
)
def test_config_errors(table: dict[str, Any], field: str, reason: str) -> None:
    with pytest.raises(ConfigError) as err:
        channel_from_config(table, W, seed=0)
    assert err.value.field == field
    assert reason in err.value.reason
