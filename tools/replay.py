"""``teleop-replay DIR``: saved traces as a rerun recording after the fact (DIR as ``--help`` says).

Written with the live sinks' layout (:func:`teleop.tools.recording.record_trace`) to ``DIR/replay.rrd`` by
default (not a demo's ``recording.rrd``). The scenario: ``--scenario``, else the run's ``meta.json`` /
``summary.json`` / ``report.json``, else ``paper-law2``; one whose arms have another number of links
than the trace is refused (exit 2).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from teleop.shared.config import ConfigError
from teleop.shared.core.scenario import load_scenario
from teleop.shared.core.trace import load_run
from teleop.shared.runtime.cli import command_parser
from teleop.shared.runtime.telemetry.layout import recording_id_for
from teleop.shared.runtime.telemetry.viewer import disable_analytics, parse_viewer, viewer_hints
from teleop.tools.recording import record_trace, summarize_recording

DEFAULT_SCENARIO = "paper-law2"


def scenario_name(path: Path, explicit: str | None) -> tuple[str, str]:
    """(scenario name or path, where it came from)."""
    if explicit:
        return explicit, "--scenario"
    directory = path if path.is_dir() else path.parent
    for name in ("meta.json", "summary.json", "report.json"):
        try:
            doc: Any = json.loads((directory / name).read_text())
        except (OSError, ValueError):
            continue
        if name == "report.json" and isinstance(doc, dict):  # teleop-soak: the profile's scenario file
            doc = doc.get("meta")
        for key in ("scenario_path", "scenario"):
            value = doc.get(key) if isinstance(doc, dict) else None
            if isinstance(value, str) and value:
                if key == "scenario_path" and not Path(value).exists():
                    continue
                return value, str(directory / name)
    return DEFAULT_SCENARIO, "default"


def build_parser() -> argparse.ArgumentParser:
    parser = command_parser(
        "teleop-replay",
        "Turn saved traces into a rerun recording after the fact: DIR is a teleop-sim output (trace.npz) or a "
        "teleop-demo / teleop-soak run directory (local.npz and remote.npz); the recording has the live sinks' "
        "entity layout.",
        ["teleop-replay out/demo --out out/demo/replay.rrd", "teleop-replay out/sim --viewer spawn"],
    )
    parser.add_argument(
        "trace", type=Path, help="a run directory (trace.npz, or local.npz + remote.npz) or a trace.npz"
    )
    parser.add_argument("--out", type=Path, help="the .rrd to write (default DIR/replay.rrd)")
    parser.add_argument(
        "--viewer", default="save", help="save (file only, default) | spawn[=MEMORY_LIMIT] | connect[=URL] | none"
    )
    parser.add_argument("--scenario", help="scenario name or path (default: from meta/summary.json)")
    parser.add_argument("--session", help="session name, which fixes the recording id (default: DIR name)")
    parser.add_argument("--draw-hz", type=float, default=30.0, help="scene frames per second of trace time")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        viewer = parse_viewer(args.viewer)
    except ValueError as exc:
        print(f"teleop-replay: {exc}", file=sys.stderr)
        return 2
    if not (math.isfinite(args.draw_hz) and args.draw_hz > 0.0):
        print(f"teleop-replay: --draw-hz must be a finite number > 0, got {args.draw_hz:g}", file=sys.stderr)
        return 2
    disable_analytics()
    directory = args.trace if args.trace.is_dir() else args.trace.parent
    name, source = scenario_name(args.trace, args.scenario)
    try:
        scenario = load_scenario(name)
    except ConfigError as exc:
        print(f"teleop-replay: bad scenario {name!r} (from {source}): {exc}", file=sys.stderr)
        return 2
    try:
        trace = load_run(args.trace)
    except (OSError, ValueError) as exc:
        print(f"teleop-replay: {exc}", file=sys.stderr)
        return 2
    out = args.out or directory / "replay.rrd"
    session = args.session or directory.resolve().name
    try:
        record_trace(trace, out, session=session, scenario=scenario, viewer=viewer, draw_hz=args.draw_hz)
    except ValueError as exc:  # e.g. a 3-joint trace with a 2-link scenario
        print(f"teleop-replay: {args.trace} does not fit scenario {scenario.name} (from {source}): {exc}",
              file=sys.stderr)  # fmt: skip
        return 2
    entities = summarize_recording(out)["entities"]
    local = sum(1 for k in entities if k.startswith("/local/"))
    remote = sum(1 for k in entities if k.startswith("/remote/"))
    span = max((e.t_last for e in entities.values()), default=0.0)
    print(
        f"teleop-replay: wrote {out} (scenario {scenario.name} from {source}, session {session!r}, "
        f"recording id {recording_id_for(session)}): {local} local + {remote} remote entities, "
        f"station_time up to {span:.3f} s"
    )
    for hint in viewer_hints(out):
        print(f"  {hint}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
