"""How well a run worked, from its trace: chatter, transparency, settling, a verdict. Pure.

Every function takes the merged trace of a run (column arrays, one row per tick, as ``teleop-sim``
writes it or :func:`merge_views` builds from the two daemons' traces) and, where it needs one, the
parsed scenario. Per-joint columns are (N, n) and every per-joint figure a list of n values;
``f_contact`` is a world-frame force (N, 2). Definitions are in docs/PAPER.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from teleop.shared.core.coupling import CouplingMode
from teleop.shared.core.trace import merge_views

SMOOTH_WINDOW_S = 0.010
"""Centred moving average whose residual is the high-frequency torque content (s; 11 samples at 1 kHz)."""
CONTACT_N = 1.0
"""A contact force above this (N) counts as contact."""
CONTACT_GUARD_S = 1.0
"""Free space is this far (s) from any contact (beyond the paper's round trip, so no reflected force)."""
SETTLED = (5.0, 10.0)
"""The settled part of free motion (s): the paper's laws have converged, the operator is not yet acting."""
CONVERGED_RAD = 1e-2
"""|e| below this counts as converged (rad)."""
SETTLED_E_MAX_RAD = 0.05
"""The verdict's bound on the settled |e| (rad): what the tests ask of Law 2 under the paper's delays."""
COUPLED_SHARE_MIN = 0.9
"""The verdict's least share of ticks coupled on each side, from when it first coupled."""


def scenario_time(trace: Mapping[str, np.ndarray]) -> np.ndarray:
    """Scenario time of each row (s): ``t_scenario`` of a daemon's trace, else ``t``."""
    return np.asarray(trace["t_scenario"] if "t_scenario" in trace else trace["t"], dtype=float)


def _dt(t: np.ndarray) -> float:
    """The median step of ``t`` (s), as ``np.median(np.diff(t))`` computes it (whose first call imports
    numpy.ma, ~15 ms of a teleop-sim run)."""
    if len(t) < 2:
        return 0.0
    d = np.diff(t)
    m = len(d) // 2
    if np.isnan(d).any():
        return math.nan
    if len(d) % 2:
        return float(np.partition(d, m)[m])
    part = np.partition(d, (m - 1, m))
    return float((part[m - 1] + part[m]) / 2.0)


def high_frequency(x: np.ndarray, n: int) -> np.ndarray:
    """``x`` minus its ``n``-sample centred moving average (``n`` odd), on the rows where it is defined."""
    if len(x) < n:
        return np.zeros(0)
    h = n // 2
    return x[h : len(x) - h] - np.convolve(x, np.ones(n) / n, mode="valid")


def chatter(trace: Mapping[str, np.ndarray], window: tuple[float, float] = SETTLED, *,
            smooth_s: float = SMOOTH_WINDOW_S) -> dict[str, Any] | None:  # fmt: skip
    """RMS per joint (N m) over ``window`` (s) of the torque minus its centred moving average over
    ``smooth_s`` (an odd number of ticks, 11 at 1 kHz); None when the window holds too few rows."""
    t = scenario_time(trace)
    mask = (t >= window[0]) & (t < window[1])
    n = int(round(smooth_s / _dt(t))) + 1 if len(t) > 1 else 0
    n += 1 - n % 2
    if n < 3 or mask.sum() < 2 * n:
        return None
    out: dict[str, Any] = {"window_s": list(window), "smoothing_samples": n}
    worst = 0.0
    for key in ("tau_l", "tau_r"):
        if key not in trace:
            continue
        tau = np.asarray(trace[key])
        rms = [float(np.sqrt(np.mean(high_frequency(tau[mask, j], n) ** 2))) for j in range(tau.shape[1])]
        out[f"{key}_Nm"] = rms
        worst = max(worst, *rms)
    out["max_Nm"] = worst
    return out


def contact(trace: Mapping[str, np.ndarray]) -> np.ndarray:
    """Rows in contact (|f_contact| > CONTACT_N), bool (N,)."""
    f = trace.get("f_contact")
    if f is None:
        return np.zeros(len(trace["t"]), dtype=bool)
    return np.asarray(np.hypot(f[:, 0], f[:, 1]) > CONTACT_N)


def operator_active(trace: Mapping[str, np.ndarray]) -> np.ndarray:
    """Rows where the operator holds a set-point (bool)."""
    sp = trace.get("setpoint")
    if sp is None:
        return np.zeros(len(trace["t"]), dtype=bool)
    return np.asarray(np.isfinite(sp[:, 0]))


def free_space_damping(trace: Mapping[str, np.ndarray]) -> float | None:
    """Apparent damping the operator feels in free space (N m s/rad), or None without such motion.

    sum(tau_h . dq_l) / sum(|dq_l|^2) over the rows where the operator acts, from CONTACT_GUARD_S
    after the last contact: over a motion from rest to rest with gravity compensated, inertia and
    springs give back what they take, so this is the viscous part (b_l + b_r for a PD+d pair).
    """
    t = scenario_time(trace)
    mask = operator_active(trace)
    touching = np.nonzero(contact(trace))[0]
    if len(touching):
        mask &= t >= t[touching[-1]] + CONTACT_GUARD_S
    dq, tau = trace["dq_l"][mask], trace["tau_h"][mask]
    speed2 = float((dq * dq).sum())
    if not mask.any() or speed2 <= 1e-12:
        return None
    return float((tau * dq).sum()) / speed2


def _within(trace: Mapping[str, np.ndarray], window: tuple[float, float] | None) -> np.ndarray:
    t = scenario_time(trace)
    return np.ones(len(t), dtype=bool) if window is None else (t >= window[0]) & (t < window[1])


def contact_position_error(
    trace: Mapping[str, np.ndarray], window: tuple[float, float] | None = None
) -> dict[str, float] | None:
    """Master-to-remote position gap in contact, max over joints of |q_l - q_r| (rad): mean and max,
    over ``window`` (s; None: all contact rows)."""
    mask = contact(trace) & _within(trace, window)
    if not mask.any():
        return None
    gap = np.abs(trace["q_l"][mask] - trace["q_r"][mask]).max(axis=1)
    return {"mean_rad": float(gap.mean()), "max_rad": float(gap.max())}


def reflected(trace: Mapping[str, np.ndarray], key: str, t: np.ndarray) -> np.ndarray:
    """``trace[key]`` (remote side) as the local side sees it: at t - delay_l(t) (NaN where unknown)."""
    value = np.asarray(trace[key], dtype=float)
    delay = np.asarray(trace.get("delay_l", np.zeros(len(t))), dtype=float)
    when = t - np.where(np.isfinite(delay), delay, np.nan)
    ok = np.isfinite(when)
    out = np.full(value.shape, np.nan)
    if value.ndim == 1:
        out[ok] = np.interp(when[ok], t, value)
    else:
        for j in range(value.shape[1]):
            out[ok, j] = np.interp(when[ok], t, value[:, j])
    return out


def force_tracking(trace: Mapping[str, np.ndarray], window: tuple[float, float] | None = None) -> dict[str, Any] | None:
    """RMS of tau_h(t) - tau_e(t - T_r(t)) per joint (N m) over the rows where the remote sample the
    local side uses was in contact (perfect force feedback: 0), within ``window`` (s; None: all)."""
    t = scenario_time(trace)
    if "tau_e" not in trace or "f_contact" not in trace:
        return None
    f_seen = reflected(trace, "f_contact", t)
    mask = (np.hypot(f_seen[:, 0], f_seen[:, 1]) > CONTACT_N) & _within(trace, window)
    if not mask.any():
        return None
    err = trace["tau_h"][mask] - reflected(trace, "tau_e", t)[mask]
    rms = [float(np.sqrt(np.mean(err[:, j] ** 2))) for j in range(err.shape[1])]  # per column: the same sums as 1-D
    return {"rms_Nm": rms, "rows": int(mask.sum())}


def pulse_felt(trace: Mapping[str, np.ndarray], pulses: list[tuple[float, float]]) -> list[dict[str, Any]]:
    """Torque the operator feels from each disturbance pulse on the remote arm, per joint (N m): the
    largest |tau_h - its mean over the second before| from the pulse's start to 1 s after its end."""
    t = scenario_time(trace)
    out = []
    for start, stop in pulses:
        before = (t >= start - 1.0) & (t < start)
        during = (t >= start) & (t < stop + 1.0)
        if not before.any() or not during.any():
            continue
        base = trace["tau_h"][before].mean(axis=0)
        dev = np.abs(trace["tau_h"][during] - base).max(axis=0)
        out.append({"window_s": [start, stop], "peak_change_Nm": [float(v) for v in dev]})
    return out


def setpoint_errors(trace: Mapping[str, np.ndarray], times: list[float]) -> list[dict[str, Any]]:
    """|q_set - q_l| and tau_h at the end of each set-point phase; ``times``: the scripted set-point
    times (s), phase k ending at the next one or the trace's end."""
    t = scenario_time(trace)
    sp = trace.get("setpoint")
    out: list[dict[str, Any]] = []
    if sp is None or not len(t):
        return out
    ends = [*times[1:], float("inf")]
    for start, stop in zip(times, ends, strict=True):
        rows = np.nonzero((t >= start) & (t < stop))[0]
        if not len(rows):
            continue
        i = rows[-1]
        err = np.abs(sp[i] - trace["q_l"][i])
        out.append({
            "from_s": start, "at_s": float(t[i]), "setpoint_rad": [float(v) for v in sp[i]],
            "q_l_rad": [float(v) for v in trace["q_l"][i]], "error_rad": [float(v) for v in err],
            "tau_h_Nm": [float(v) for v in trace["tau_h"][i]],
        })  # fmt: skip
    return out


def max_error(trace: Mapping[str, np.ndarray]) -> np.ndarray:
    """max over joints and sides of |e_l|, |e_r| per row (rad)."""
    return np.maximum(np.abs(trace["e_l"]).max(axis=1), np.abs(trace["e_r"]).max(axis=1))


def convergence_time(t: np.ndarray, err: np.ndarray, *, start: float = 0.0, stop: float = 10.0,
                     tol: float = CONVERGED_RAD) -> float | None:  # fmt: skip
    """First time in [start, stop) after which ``err`` stays below ``tol`` until ``stop`` (s), or None."""
    mask = (t >= start) & (t < stop)
    if not mask.any():
        return None
    below = err[mask] < tol
    if not below[-1]:
        return None
    above = np.nonzero(~below)[0]
    return float(t[mask][above[-1] + 1]) if len(above) else float(t[mask][0])


def free_motion_end(scenario: Any) -> float:
    """End of free motion (s): the first set-point, or the scenario's end."""
    points = scenario.operator.script.points
    return float(points[0][0]) if points else float(scenario.duration)


def engage_time(trace: Mapping[str, np.ndarray]) -> float | None:
    """When the law starts acting on both sides (first row with alpha > 0 on each, the later), s."""
    t = scenario_time(trace)
    firsts = []
    for key in ("alpha_l", "alpha_r"):
        if key not in trace:
            return None
        on = np.nonzero(np.asarray(trace[key]) > 0.0)[0]
        if not len(on):
            return None
        firsts.append(t[on[0]])
    return float(max(firsts))


def settling(trace: Mapping[str, np.ndarray], scenario: Any, *, tol: float = CONVERGED_RAD) -> dict[str, Any] | None:
    """Law 1: Lemma 3's bound from the state at engagement (:func:`engage_time`) beside the measured
    settling (until max |e| stays below ``tol`` rad to the end of free motion); ``bound_holds``:
    measured <= bound. The bound is a theorem for a law at full weight from t0 (``start = "history"``),
    not for the default ramp.
    """
    from teleop.shared.core.stability import lemma3_bound
    from teleop.shared.model.laws import FiniteTimeLaw

    law = scenario.make_law("local")
    t0 = engage_time(trace)
    if not isinstance(law, FiniteTimeLaw) or t0 is None:
        return None
    t = scenario_time(trace)
    i = int(np.searchsorted(t, t0))
    row = {k: tuple(float(v) for v in trace[k][i]) for k in ("q_l", "q_r", "dq_l", "dq_r")}
    bound = lemma3_bound(
        law, (scenario.local.arm, scenario.remote.arm), (row["q_l"], row["q_r"]), (row["dq_l"], row["dq_r"])
    )
    done = convergence_time(t, max_error(trace), start=t0, stop=free_motion_end(scenario), tol=tol)
    measured = None if done is None else done - t0
    return {
        **bound,
        "engaged_at_s": t0,
        "tolerance_rad": tol,
        "measured_settling_s": measured,
        "bound_holds": measured is not None and measured <= bound["finite_time_bound_s"],
    }


def mode_figures(trace: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """Per side: when the coupling first reached full weight (s), the share of ticks coupled
    from then on (the start-up wait and ramp are not counted against it), the number of holds
    (entries into CouplingMode.HOLDING)."""
    t = scenario_time(trace)
    out: dict[str, Any] = {}
    for side in ("l", "r"):
        mode = trace.get(f"mode_{side}")
        if mode is None or not len(mode):
            continue
        m = np.asarray(mode)
        on = np.nonzero(m == CouplingMode.COUPLED)[0]
        out[f"coupled_from_s_{side}"] = float(t[on[0]]) if len(on) else None
        out[f"coupled_share_{side}"] = float(np.mean(m[on[0] :] == CouplingMode.COUPLED)) if len(on) else 0.0
        out[f"holds_{side}"] = int(np.sum((m[1:] == CouplingMode.HOLDING) & (m[:-1] != CouplingMode.HOLDING)))
    return out


def passivity_figures(trace: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """The passivity layer's figures (docs/PASSIVITY.md), when it ran (its columns not all zero): per
    side the controller's duty (share of ticks it added damping), the largest energy generated
    max(-W, 0) summed over the channels (J), the final energy in, out and dissipated (J, summed), and
    the pair's E_diss / E_in (both sides summed). Empty without the layer."""
    out: dict[str, Any] = {}
    sides = [s for s in ("l", "r") if f"E_in_{s}" in trace and np.asarray(trace[f"E_in_{s}"]).any()]
    if not sides:
        return out
    e_in = e_diss = 0.0
    for s in sides:
        alpha, w = np.asarray(trace[f"alpha_pc_{s}"]), np.asarray(trace[f"W_{s}"])
        ins, diss = np.asarray(trace[f"E_in_{s}"])[-1].sum(), np.asarray(trace[f"E_diss_{s}"])[-1].sum()
        out[f"passivity_duty_{s}"] = float(np.mean((alpha > 0.0).any(axis=1)))
        out[f"passivity_generated_max_J_{s}"] = float(np.clip(-w, 0.0, None).sum(axis=1).max())
        out[f"passivity_E_in_J_{s}"] = float(ins)
        out[f"passivity_E_out_J_{s}"] = float(np.asarray(trace[f"E_out_{s}"])[-1].sum())
        out[f"passivity_E_diss_J_{s}"] = float(diss)
        e_in, e_diss = e_in + ins, e_diss + diss
    out["passivity_diss_over_in"] = float(e_diss / e_in) if e_in > 0.0 else None
    return out


def quality(trace: Mapping[str, np.ndarray], scenario: Any) -> dict[str, Any]:
    """Every figure of a run: chatter, transparency, settling, convergence (JSON-ready); ``joints``
    is n, the length of every per-joint list in it."""
    t = scenario_time(trace)
    end_free = free_motion_end(scenario)
    settled = (t >= SETTLED[0]) & (t < min(SETTLED[1], end_free))
    err = max_error(trace)
    f = trace.get("f_contact")
    in_contact = contact(trace)
    force = np.hypot(f[:, 0], f[:, 1]) if f is not None else np.zeros(len(t))
    pulses = [(p.start, p.stop) for side, p in scenario.disturbance.pulses if side == "remote"]
    return {
        "joints": int(np.asarray(trace["q_l"]).shape[1]),
        "chatter": chatter(trace, (SETTLED[0], min(SETTLED[1], end_free))),
        "settled_max_abs_e_rad": float(err[settled].max()) if settled.any() else None,
        "converge_below_1e-2_s": convergence_time(t, err, stop=end_free),
        "free_space_damping_Nms_per_rad": free_space_damping(trace),
        "contact_position_error": contact_position_error(trace),
        "contact_time_s": float(in_contact.sum() * _dt(t)),
        "contact_force_N": {"median": float(np.median(force[in_contact])), "peak": float(force.max())}
        if in_contact.any()
        else None,
        "force_tracking": force_tracking(trace),
        "pulse_felt": pulse_felt(trace, pulses),
        "setpoint_errors": setpoint_errors(trace, [p[0] for p in scenario.operator.script.points]),
        **mode_figures(trace),
        **passivity_figures(trace),
    }


def verdict(q: Mapping[str, Any]) -> tuple[bool, str]:
    """One line on whether control worked, from :func:`quality`'s figures."""
    share = min(q.get("coupled_share_l", 0.0), q.get("coupled_share_r", 0.0))
    e = q.get("settled_max_abs_e_rad")
    holds = q.get("holds_l", 0) + q.get("holds_r", 0)
    problems = []
    if share < COUPLED_SHARE_MIN:
        problems.append(f"coupled only {share:.0%}")
    if e is not None and not e <= SETTLED_E_MAX_RAD:
        problems.append(f"settled |e| above {SETTLED_E_MAX_RAD} rad")
    force = q.get("contact_force_N") or {}
    contact = f"contact {q.get('contact_time_s', 0.0):.3g} s" + (
        f" (median {force['median']:.0f} N, peak {force['peak']:.0f} N)" if force else ""
    )
    e_text = f"{e:.2g} rad" if e is not None else "-"
    ok = not problems and e is not None
    if problems:
        head = "control did not work: " + ", ".join(problems)
    else:
        head = "control worked" if ok else f"not judged (no settled window: the run ends before {SETTLED[0]:g} s)"
    starts = [v for v in (q.get("coupled_from_s_l"), q.get("coupled_from_s_r")) if v is not None]
    since = f"from {max(starts):.2f} s " if len(starts) == 2 else ""
    line = (f"verdict: {head}; coupled {since}{share:.1%} of ticks, max settled |e| {e_text}, {contact}, "
            f"{holds} hold(s)")  # fmt: skip
    if "passivity_diss_over_in" in q:  # the layer ran
        ratio = q["passivity_diss_over_in"]
        duty = "/".join(f"{q[f'passivity_duty_{s}']:.1%}" for s in ("l", "r") if f"passivity_duty_{s}" in q)
        gen = max(q.get(f"passivity_generated_max_J_{s}", 0.0) for s in ("l", "r"))
        line += (f"; passivity: duty {duty} (local/remote), E_diss/E_in {'-' if ratio is None else f'{ratio:.3g}'}, "
                 f"largest energy generated {gen:.2g} J")  # fmt: skip
    return ok, line


def quality_of_views(
    local: Mapping[str, np.ndarray], remote: Mapping[str, np.ndarray], scenario: Any
) -> dict[str, Any]:
    """:func:`quality`, with its ``verdict`` line, of a real-time run from the two daemons' traces (the
    remote view resampled onto the local ticks, on scenario time); ValueError when either is empty."""
    if not len(local.get("t", ())) or not len(remote.get("t", ())):
        raise ValueError("a station's trace is empty")
    trace = merge_views(local, remote)
    trace["t"] = scenario_time(local)
    q = quality(trace, scenario)
    q["verdict"] = verdict(q)[1]
    return q


VERDICTS = ("converged", "oscillating", "unsettled", "saturated", "held", "diverged")
"""What :func:`classify` can say of a run, from the best to the worst (categorical order of the maps);
docs/SWEEP.md ("Verdict") defines each."""
DIVERGED_RAD = 1.0
"""A gap above this (rad) that is still growing over the window counts as divergence."""
OSCILLATING_GAP_OVER_E = 3.0
"""The swap mode: the window's gap max_j |q_l - q_r| at least this many times its max |e|."""
PERIODIC_MIN = 0.5
"""Least normalised autocorrelation peak (at a lag in [PERIOD_MIN_S, window / 2]) that counts as periodic."""
PERIOD_MIN_S = 0.2
"""Shortest period (s) looked for in the gap (below it: chatter, not the swap mode)."""
SATURATED_SHARE = 0.05
"""A torque at its limit (within 0.1 %) on more than this share of the window's rows: saturated."""


def judged_window(trace: Mapping[str, np.ndarray], scenario: Any) -> tuple[float, float]:
    """The window :func:`classify` judges (s): the second half of free motion (of the run, if shorter;
    :func:`free_motion_end`): 5-10 s, the ``SETTLED`` window, for the paper's scenarios."""
    t = scenario_time(trace)
    end = min(free_motion_end(scenario), float(t[-1]) + _dt(t) if len(t) else 0.0)
    return (end / 2.0, end)


def periodicity(x: np.ndarray, dt: float, *, min_lag_s: float = PERIOD_MIN_S) -> tuple[float, float | None]:
    """(highest local peak of the normalised autocorrelation, its lag in s) of ``x`` minus its linear
    trend, lags in [min_lag_s, len(x) dt / 2]; (0, None) when ``x`` is constant, too short or has no
    such peak. 1 is perfectly periodic."""
    n = len(x)
    lo, hi = max(1, int(round(min_lag_s / dt))) if dt > 0 else 1, n // 2
    if n < 8 or hi <= lo:
        return 0.0, None
    k = np.arange(n)
    y = x - np.polyval(np.polyfit(k, x, 1), k)
    energy = float(y @ y)
    if energy <= 1e-18 * n:
        return 0.0, None
    size = 1 << int(np.ceil(np.log2(2 * n)))
    spec = np.fft.rfft(y, size)
    acf = np.fft.irfft(spec * np.conj(spec), size)[:n] / energy
    acf = acf * n / (n - k)  # unbiased: lag l averages n - l products
    inner = acf[lo:hi]
    peaks = np.nonzero((inner[1:-1] > inner[:-2]) & (inner[1:-1] >= inner[2:]))[0] + 1  # local maxima only
    if not len(peaks):
        return 0.0, None
    lag = lo + int(peaks[np.argmax(inner[peaks])])
    return float(acf[lag]), float(lag * dt)


def decay_rate(t: np.ndarray, gap: np.ndarray, *, start: float, stop: float, block_s: float = 0.5) -> float | None:
    """Exponential decay rate (1/s; > 0 decays) over [start, stop) of the gap's envelope, its maximum
    over blocks of ``block_s``: minus the least-squares slope of its log. None below 3 blocks."""
    mask = (t >= start) & (t < stop) & np.isfinite(gap)
    if not mask.any():
        return None
    tt, g = t[mask], gap[mask]
    edges = np.arange(tt[0], tt[-1] + 1e-12, block_s)
    idx = np.searchsorted(tt, edges)
    peaks = [(tt[a], float(g[a:b].max())) for a, b in zip(idx[:-1], idx[1:], strict=True) if b > a]
    peaks = [(x, y) for x, y in peaks if y > 0.0]
    if len(peaks) < 3:
        return None
    x, y = np.array(peaks).T
    return float(-np.polyfit(x, np.log(y), 1)[0])


def classify(
    trace: Mapping[str, np.ndarray], scenario: Any, window: tuple[float, float] | None = None
) -> dict[str, Any]:
    """The verdict of a run (one of ``VERDICTS``, checked in the order diverged, held, saturated,
    converged, oscillating, else unsettled) over ``window`` (s; default :func:`judged_window`), with the
    figures it rests on (JSON-ready): the window's max and RMS of ``gap`` = max_j |q_l - q_r| and of e
    (rad), the gap's periodicity, period and decay rate from engagement, the share of rows at a torque
    limit, the run's peak torques (N m). A hold counts when it began before the window's end.
    """
    t = scenario_time(trace)
    lo, hi = judged_window(trace, scenario) if window is None else window
    mask = (t >= lo) & (t < hi)
    gap_all = np.abs(trace["q_l"] - trace["q_r"]).max(axis=1)
    e_all = max_error(trace)
    gap, e = gap_all[mask], e_all[mask]
    finite = bool(all(np.isfinite(trace[k]).all() for k in ("q_l", "q_r", "dq_l", "dq_r", "tau_l", "tau_r")))
    limits = {"tau_l": np.asarray(scenario.local.torque_limit), "tau_r": np.asarray(scenario.remote.torque_limit)}
    at_limit = np.zeros(int(mask.sum()), dtype=bool)
    for key, limit in limits.items():
        at_limit |= (np.abs(trace[key][mask]) >= 0.999 * limit).any(axis=1)
    # a hold counts when it began before the window's end (it shaped what the window shows); later
    # ones (a disturbance pulse in contact) are the run's ``holds``, not this verdict's
    modes = mode_figures({k: v[t < hi] for k, v in trace.items() if k in ("t", "t_scenario", "mode_l", "mode_r")})
    engaged = all(modes.get(f"coupled_from_s_{s}") is not None for s in ("l", "r"))  # not yet: no hold, just early
    held = modes.get("holds_l", 0) + modes.get("holds_r", 0) > 0 or (
        engaged and min(modes.get("coupled_share_l", 0.0), modes.get("coupled_share_r", 0.0)) < COUPLED_SHARE_MIN
    )
    strength, period = periodicity(gap, _dt(t)) if finite and len(gap) else (0.0, None)
    t0 = engage_time(trace)
    figures: dict[str, Any] = {
        "window_s": [lo, hi],
        "max_gap_rad": float(gap.max()) if len(gap) else None,
        "rms_gap_rad": float(np.sqrt(np.mean(gap**2))) if len(gap) else None,
        "max_e_rad": float(e.max()) if len(e) else None,
        "rms_e_rad": float(np.sqrt(np.mean(e**2))) if len(e) else None,
        "gap_periodicity": strength,
        "gap_period_s": period,
        "gap_decay_rate_per_s": decay_rate(t, gap_all, start=t0, stop=hi) if t0 is not None and finite else None,
        "saturated_share": float(at_limit.mean()) if len(at_limit) else 0.0,
        "peak_tau_l_Nm": float(np.abs(trace["tau_l"]).max()) if len(t) else None,
        "peak_tau_r_Nm": float(np.abs(trace["tau_r"]).max()) if len(t) else None,
    }
    half = len(gap) // 2
    if not finite or not len(gap):
        verdict_name = "diverged" if not finite else "unsettled"
    elif gap.max() > DIVERGED_RAD and gap[half:].max() >= gap[:half].max():
        verdict_name = "diverged"
    elif held:
        verdict_name = "held"
    elif figures["saturated_share"] > SATURATED_SHARE:
        verdict_name = "saturated"
    elif gap.max() < CONVERGED_RAD:
        verdict_name = "converged"
    elif gap.max() >= OSCILLATING_GAP_OVER_E * e.max() and strength >= PERIODIC_MIN:
        verdict_name = "oscillating"
    else:
        verdict_name = "unsettled"
    return {"verdict": verdict_name, **figures}
