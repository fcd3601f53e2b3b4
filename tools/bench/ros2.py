"""``make bench``'s ROS 2 stage: the daemon pair with ``--ros2`` at 100 Hz against off, side by side.

Alternating runs of teleop-demo (``--viewer none``), each beside its own idle probe: off, then with both
stations publishing on ROS 2 through a Zenoh router in this process (router mode, what rmw_zenohd is)
with a plain subscriber on every ROS key (what ``ros2 topic echo`` makes the router deliver). Per mode,
the median over runs of the worse station's tick lateness p99 and step cost p50, and the probe's p99.
Also the cost of encoding one JointState: the patched template against rosbags' encoder, per call.

Threads: the router's subscriber callback (a Zenoh thread) only increments a counter under a lock.
"""

from __future__ import annotations

import statistics
import threading
import time
from collections.abc import Callable
from typing import Any

from teleop.tools.tables import fmt_number

GOAL = "tick lateness p99 and step cost p50 within 5 % of off (issue 28)"


def encode_cost(calls: int = 20000) -> dict[str, float]:
    """Median us per JointState (2 joints): Template.patch vs building and encoding with rosbags."""
    from teleop.shared.ros2 import messages as m

    make = m.joint_state(["a_1", "a_2"])
    template = m.Template.build(m.JOINT_STATE, make, 6, stamped=True)
    values = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    store = m.typestore()

    def timed(fn: Callable[[], Any]) -> float:
        samples = []
        for _ in range(calls):
            t0 = time.perf_counter_ns()
            fn()
            samples.append(time.perf_counter_ns() - t0)
        return statistics.median(samples) / 1e3

    patch = timed(lambda: template.patch((12, 5), values))
    library = timed(lambda: store.serialize_cdr(make((12, 5), values), m.JOINT_STATE))
    return {"patch_us": patch, "rosbags_us": library}


def router_session(port: int) -> Any:
    """A Zenoh router listening on loopback ``port``, multicast scouting off (what rmw_zenohd is to
    the ROS side; the stations' ROS sessions connect to it as clients)."""
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


class _Router:
    """A Zenoh router on ``port`` counting what arrives on domain 0's keys."""

    def __init__(self, port: int) -> None:
        self.session = router_session(port)
        self.received = 0
        self._lock = threading.Lock()
        self.sub = self.session.declare_subscriber("0/**", self._count)

    def _count(self, sample: Any) -> None:
        with self._lock:
            self.received += 1

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def _median(values: list[Any]) -> Any:
    vals = [v for v in values if v is not None]
    return statistics.median(vals) if vals else None


def bench_ros2(duration: float, port: int, rounds: int, bench_demo: Callable[..., dict[str, Any]]) -> dict[str, Any]:
    """``rounds`` runs of each mode, alternating (off first, then on first), each beside an idle probe;
    ``bench_demo``: :func:`teleop.tools.bench.suite.bench_demo` (one demo beside its probe)."""
    router_port = port + 40
    modes = {"off": (), "ros2": ("--ros2", "0", "--ros2-router", f"tcp/127.0.0.1:{router_port}", "--ros2-rate", "100")}
    runs: dict[str, list[dict[str, Any]]] = {m: [] for m in modes}
    received: list[int] = []
    for r in range(rounds):
        order = list(modes) if r % 2 == 0 else list(modes)[::-1]
        for i, mode in enumerate(order):
            router = _Router(router_port) if mode == "ros2" else None
            try:
                runs[mode].append(bench_demo(duration, port + 2 * (2 * r + i), modes[mode]))
            finally:
                if router is not None:
                    router.close()
                    received.append(router.received)
    out: dict[str, Any] = {"duration_s": duration, "rounds": rounds, "modes": {}, "received": received,
                           "encode": encode_cost()}  # fmt: skip

    def worst(x: dict[str, Any], figure: Callable[[dict[str, Any]], Any]) -> Any:
        return max(figure(st) for st in x["stations"].values())

    for mode, results in runs.items():
        ok = [x for x in results if not x.get("exit_code") and x.get("lateness_p99_us") is not None]
        out["modes"][mode] = {
            "runs": len(results), "ok": len(ok),
            "lateness_p99_us": _median([x["lateness_p99_us"] for x in ok]),
            "lateness_p99_each_us": [round(x["lateness_p99_us"]) for x in ok],
            "step_p50_us": _median([worst(x, lambda st: (st.get("step_cost_us") or {}).get("p50") or 0.0) for x in ok]),
            "step_p50_each_us": [round(worst(x, lambda st: (st.get("step_cost_us") or {}).get("p50") or 0.0), 1)
                                 for x in ok],
            "probe_lateness_p99_us": _median([((x.get("probe") or {}).get("lateness_us") or {}).get("p99") for x in ok]),
            "missed_ticks": _median([x["missed_ticks"] for x in ok]),
            "errors": [x.get("error") or f"exit {x.get('exit_code')}" for x in results if x not in ok],
        }  # fmt: skip
    return out


def _ratio(on: Any, off: Any) -> str:
    return f"{(on / off - 1) * 100:+.1f} %" if on is not None and off else "-"


def ros2_rows(r: dict[str, Any]) -> list[list[str]]:
    """Table rows (benchmark, median, tail, note) of :func:`bench_ros2`."""

    def failed_row(what: str, error: Any) -> list[str]:
        return [what, "-", "-", str(error)]

    if not r or "modes" not in r:
        return [failed_row("daemons with --ros2 100 Hz vs off", r.get("error", "not run"))] if r else []
    off, on = r["modes"].get("off") or {}, r["modes"].get("ros2") or {}
    what = f"teleop-demo {r['duration_s']:g} s x {r['rounds']} each, alternating; worse station, median over runs"
    enc = r.get("encode") or {}
    rows = [
        ["tick lateness p99 (us), off vs --ros2 100 Hz",
         f"{fmt_number(off.get('lateness_p99_us'), 0)} vs {fmt_number(on.get('lateness_p99_us'), 0)} "
         f"({_ratio(on.get('lateness_p99_us'), off.get('lateness_p99_us'))})",
         f"probe {fmt_number(off.get('probe_lateness_p99_us'), 0)} vs {fmt_number(on.get('probe_lateness_p99_us'), 0)}",
         f"{what}; runs {off.get('lateness_p99_each_us')} vs {on.get('lateness_p99_each_us')}; goal: {GOAL}"],
        ["station step cost p50 (us), off vs --ros2 100 Hz",
         f"{fmt_number(off.get('step_p50_us'), 1)} vs {fmt_number(on.get('step_p50_us'), 1)} "
         f"({_ratio(on.get('step_p50_us'), off.get('step_p50_us'))})",
         f"missed {fmt_number(off.get('missed_ticks'))} vs {fmt_number(on.get('missed_ticks'))}",
         f"runs {off.get('step_p50_each_us')} vs {on.get('step_p50_each_us')}; ROS samples a run at the router "
         f"{r.get('received')} (9 topics x 100 Hz)"],
        ["one JointState encoded (us): patched template vs rosbags",
         f"{fmt_number(enc.get('patch_us'), 2)} vs {fmt_number(enc.get('rosbags_us'), 2)}", "-",
         "median per call, on the publisher thread (never the tick's)"],
    ]  # fmt: skip
    for mode in ("off", "ros2"):
        for err in (r["modes"].get(mode) or {}).get("errors") or []:
            rows.append(failed_row(f"ROS 2 stage, {mode} run failed", err))
    return rows
