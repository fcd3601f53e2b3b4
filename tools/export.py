"""``teleop-export DIR --mcap FILE``: a run's traces as an MCAP file of ROS 2 messages (docs/ROS2.md).

Per station (``/teleop/<session>/<side>/...``): its arm (``joint_states``, sensor_msgs/msg/JointState),
the peer's delayed view it acts on (``peer_delayed/joint_states``, JointState, positions only), the
coordination error (``coordination_error``, std_msgs/msg/Float64MultiArray), the coupling mode
(``mode``, std_msgs/msg/String) and, where the trace has it (the remote), the wall's contact force
(``contact_force``, geometry_msgs/msg/WrenchStamped). Schemas are ros2msg text and the messages CDR,
both from rosbags' Jazzy typestore; the file is written by the ``mcap`` writer under the ``ros2``
profile. Log time, publish time and header stamps are the station's scenario time on a fixed epoch,
1970-01-01T00:00:00Z (a stamp of 12.5 s is 12.5 s of scenario time).

Each topic's messages have one fixed layout, so one message is encoded by the library (with marker
numbers, to find where each number sits) and the rest are that template with their numbers patched in
by numpy; the first and last message of every topic are checked against the library's own encoding.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from teleop.shared.ros2.messages import (  # noqa: F401  (re-exported: tests and teleop-demo use them here)
    DISTRO,
    FLOAT_ARRAY,
    JOINT_STATE,
    LETTER,
    MODE_NAMES,
    PEER,
    STRING,
    WRENCH,
    Make,
    Template,
    float_array,
    joint_state,
    msgdef,
    ros_name,
    string_message,
    type_hash,
    typestore,
    wrench,
)
from teleop.shared.runtime.cli import (
    EXIT_OK,
    UsageError,
    command_parser,
    float_flag,
    int_flag,
    run_command,
    wants_debug,
)

PROG = "teleop-export"


# -- the run's traces --------------------------------------------------------------------------


def session_of(directory: Path) -> str:
    """The run's session name: summary.json's or a station summary's, else the folder's name."""
    for name in ("summary.json", "local.summary.json", "remote.summary.json"):
        try:
            doc = json.loads((directory / name).read_text())
        except (OSError, ValueError):
            continue
        if isinstance(doc, dict) and isinstance(doc.get("session"), str) and doc["session"]:
            return str(doc["session"])
    return directory.resolve().name


def station_views(run: Mapping[str, np.ndarray] | tuple[Mapping[str, np.ndarray], ...]) -> dict[str, Mapping[str, np.ndarray]]:  # fmt: skip
    """Each side's trace: the daemons' own, or teleop-sim's merged trace for both (one time grid)."""
    if isinstance(run, tuple):
        return {"local": run[0], "remote": run[1]}
    return {"local": run, "remote": run}


def scenario_seconds(view: Mapping[str, np.ndarray]) -> np.ndarray:
    """A station's scenario time per row (s): ``t_scenario`` of a daemon's trace, else ``t``."""
    return np.asarray(view["t_scenario"] if "t_scenario" in view else view["t"], dtype=np.float64)


def tick_hz(view: Mapping[str, np.ndarray]) -> float:
    """The trace's tick rate (Hz) from its median step (0 when it has fewer than two rows)."""
    t = scenario_seconds(view)
    if len(t) < 2:
        return 0.0
    step = float(np.median(np.diff(t)))
    return 1.0 / step if step > 0 else 0.0


@dataclass
class Topic:
    """One channel's messages: log times (ns) and CDR payloads."""

    name: str
    typename: str
    log_ns: np.ndarray
    payloads: list[bytes]


def _column(view: Mapping[str, np.ndarray], key: str, where: str) -> np.ndarray:
    if key not in view:
        raise UsageError(f"{where} has no column {key!r} (not a teleop trace?)")
    value = np.asarray(view[key], dtype=np.float64)
    return value[:, None] if value.ndim == 1 else value


def _rows(block: np.ndarray) -> list[bytes]:
    raw, width = block.tobytes(), block.shape[1]
    return [raw[i : i + width] for i in range(0, len(raw), width)]


def station_topics(side: str, view: Mapping[str, np.ndarray], namespace: str, every: int, where: str) -> list[Topic]:
    """A station's topics, every ``every``-th row (rows with a negative or non-finite time are left out)."""
    s, p = LETTER[side], LETTER[PEER[side]]
    t = scenario_seconds(view)
    keep = np.nonzero(np.isfinite(t) & (t >= 0.0))[0][::every]
    ns = np.round(t[keep] * 1e9).astype(np.int64)
    sec, nsec = ns // 1_000_000_000, ns % 1_000_000_000
    q, dq, tau = (_column(view, f"{name}_{s}", where)[keep] for name in ("q", "dq", "tau"))
    joints = q.shape[1]
    names = [f"{side}_joint_{j + 1}" for j in range(joints)]
    peer_names = [f"{PEER[side]}_joint_{j + 1}" for j in range(joints)]
    base = f"{namespace}/{side}"
    plan: list[tuple[str, str, Make, np.ndarray, bool]] = [
        (f"{base}/joint_states", JOINT_STATE, joint_state(names), np.hstack([q, dq, tau]), True),
        (
            f"{base}/peer_delayed/joint_states",
            JOINT_STATE,
            joint_state(peer_names, with_rates=False),
            _column(view, f"q_{p}_seen", where)[keep],
            True,
        ),  # fmt: skip
        (
            f"{base}/coordination_error",
            FLOAT_ARRAY,
            float_array("joint", joints),
            _column(view, f"e_{s}", where)[keep],
            False,
        ),  # fmt: skip
    ]
    if side == "remote" and "f_contact" in view:
        plan.append((f"{base}/contact_force", WRENCH, wrench(), _column(view, "f_contact", where)[keep], True))
    topics = []
    for name, typename, make, values, stamped in plan:
        template = Template.build(typename, make, values.shape[1], stamped=stamped)
        payloads = _rows(template.fill(sec, nsec, values))
        for i in {0, len(payloads) - 1} if payloads else ():  # the patched bytes are the library's
            stamp = (int(sec[i]), int(nsec[i])) if stamped else None
            if payloads[i] != bytes(typestore().serialize_cdr(make(stamp, values[i].tolist()), typename)):
                raise AssertionError(f"{name}: a patched message differs from the library's encoding")
        topics.append(Topic(name, typename, ns, payloads))
    modes = _column(view, f"mode_{s}", where)[keep, 0]
    known = {float(i): string_message(m) for i, m in enumerate(MODE_NAMES)}
    topics.append(Topic(f"{base}/mode", STRING, ns,
                        [known.get(float(m)) or string_message(f"UNKNOWN({m:g})") for m in modes]))  # fmt: skip
    return topics


# -- the MCAP file -----------------------------------------------------------------------------


def write_mcap(path: Path, topics: Sequence[Topic], metadata: Mapping[str, str]) -> int:
    """Write ``topics`` to ``path`` (through ``path``.tmp, renamed when complete), all messages in log-time
    order; returns the number of messages."""
    from mcap.well_known import MessageEncoding, SchemaEncoding
    from mcap.writer import CompressionType, Writer
    from teleop import __version__

    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as fh:
            writer = Writer(fh, chunk_size=4 * 2**20, compression=CompressionType.ZSTD)
            writer.start(profile="ros2", library=f"teleop-export {__version__}")
            schemas: dict[str, int] = {}
            channels = []
            for topic in topics:
                if topic.typename not in schemas:
                    schemas[topic.typename] = writer.register_schema(
                        topic.typename, SchemaEncoding.ROS2, msgdef(topic.typename).encode()
                    )
                channels.append(writer.register_channel(
                    topic.name, MessageEncoding.CDR, schemas[topic.typename],
                    {"offered_qos_profiles": "", "topic_type_hash": type_hash(topic.typename)}))  # fmt: skip
            times = np.concatenate([tp.log_ns for tp in topics]) if topics else np.zeros(0, np.int64)
            which = np.concatenate([np.full(len(tp.log_ns), k) for k, tp in enumerate(topics)]) if topics else times
            index = np.concatenate([np.arange(len(tp.log_ns)) for tp in topics]) if topics else times
            order = np.argsort(times, kind="stable")
            payloads = [tp.payloads for tp in topics]
            add = writer.add_message
            for k, i, ns in zip(which[order].tolist(), index[order].tolist(), times[order].tolist(), strict=True):
                add(channels[k], ns, payloads[k][i], ns, i + 1)
            writer.add_metadata("teleop", dict(metadata))
            writer.finish()
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return len(times)


@dataclass
class Export:
    path: Path
    messages: int
    topics: list[Topic]
    namespace: str
    every: int
    seconds: float


def export_run(directory: Path, out: Path, *, session: str | None = None, every: int | None = None,
               rate_hz: float | None = None) -> Export:  # fmt: skip
    """Write the run in ``directory`` (teleop-demo's local.npz + remote.npz, or teleop-sim's trace.npz) to
    ``out``; ``every``: each N-th tick, or ``rate_hz``: about that rate (default: every tick)."""
    from teleop.shared.core.trace import load_run

    start = time.perf_counter()
    check_output(out)
    try:
        run = load_run(directory)
    except FileNotFoundError as exc:
        raise UsageError(f"{exc} (DIR is a teleop-demo or teleop-sim output folder)") from None
    except (OSError, ValueError, EOFError) as exc:
        raise UsageError(f"{directory}: cannot read its traces ({exc})") from None
    views = station_views(run)
    hz = tick_hz(views["local"])
    if rate_hz is not None:
        if hz and rate_hz > hz * (1 + 1e-6):
            raise UsageError(f"--rate must be at most the trace's tick rate ({hz:g} Hz), got {rate_hz:g}")
        every = max(1, round(hz / rate_hz)) if hz else 1
    every = every or 1
    name = session or session_of(directory if directory.is_dir() else directory.parent)
    namespace = f"/teleop/{ros_name(name)}"
    files = {"local": "local.npz", "remote": "remote.npz"} if isinstance(run, tuple) else {"local": "trace.npz", "remote": "trace.npz"}  # fmt: skip
    topics = [tp for side, view in views.items()
              for tp in station_topics(side, view, namespace, every, f"{directory}/{files[side]}")]  # fmt: skip
    fewest = min(len(tp.payloads) for tp in topics)
    if fewest < 2:  # a run that never ticked (all times < 0), or a rate that keeps one row: not a recording
        raise UsageError(f"{directory}: {fewest} message(s) on a topic at every {every} tick(s); "
                         "nothing to export (a run with rows at t >= 0, or a higher --rate / lower --every)")  # fmt: skip
    metadata = {"session": name, "namespace": namespace, "source": str(directory), "distro": DISTRO,
                "tick_hz": f"{hz:g}", "every": str(every),
                "time": "scenario time (s) from the epoch 1970-01-01T00:00:00Z"}  # fmt: skip
    count = write_mcap(out, topics, metadata)
    return Export(out, count, topics, namespace, every, time.perf_counter() - start)


def check_output(out: Path) -> None:
    """Refuse, with one line, an output that cannot be written: a folder, a missing or read-only parent."""
    if out.is_dir():
        raise UsageError(f"--mcap {out} is a directory (name the .mcap file to write)")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise UsageError(f"--mcap {out}: no folder {parent} to write it in")
    if not os.access(parent, os.W_OK | os.X_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise UsageError(f"--mcap {out}: cannot write there (permission denied)")
    probe = parent / f".{out.name}.write-test-{os.getpid()}"  # os.access says yes to root everywhere (/proc)
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"--mcap {out}: cannot write there ({exc.strerror or exc})") from exc


def summary_line(result: Export, prog: str = PROG) -> str:
    per_topic = sorted({len(tp.payloads) for tp in result.topics})
    counts = "/".join(map(str, per_topic))
    return (f"{prog}: wrote {result.path}: {result.messages} messages on {len(result.topics)} topics under "
            f"{result.namespace}/ ({counts} a topic, every {result.every} tick{'s' if result.every > 1 else ''}) "
            f"in {result.seconds:.2f} s")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    parser = command_parser(
        PROG,
        "Write a run's traces as an MCAP file of ROS 2 messages (ros2msg schemas, CDR) that rosbag2 (ros2 bag "
        "info / play), Foxglove and rerun open: per station its arm (sensor_msgs/msg/JointState), the peer's "
        "delayed view it acts on (JointState), the coordination error (std_msgs/msg/Float64MultiArray), the "
        "coupling mode (std_msgs/msg/String) and the remote's contact force (geometry_msgs/msg/WrenchStamped), "
        "under /teleop/SESSION/local/... and /teleop/SESSION/remote/...; times are scenario time from the "
        "epoch 1970-01-01 (docs/ROS2.md).",
        ["teleop-export out/demo --mcap out/demo/run.mcap", "teleop-export out/sim --mcap sim.mcap --rate 100"],
    )
    parser.add_argument("run", type=Path, metavar="DIR",
                        help="a teleop-demo run directory (local.npz, remote.npz) or a teleop-sim output (trace.npz)")  # fmt: skip
    parser.add_argument("--mcap", type=Path, metavar="FILE", help="the .mcap to write (default DIR/recording.mcap)")
    rate = parser.add_mutually_exclusive_group()
    rate.add_argument("--rate", metavar="HZ", help="about this many messages a second per topic, at most the tick rate (default: every tick)")  # fmt: skip
    rate.add_argument("--every", metavar="N", help="every N-th tick (default 1: every tick)")
    parser.add_argument("--session", help="the topics' namespace /teleop/SESSION (default: the run's session, else DIR's name)")  # fmt: skip
    parser.add_argument("--debug", action="store_true", help="show tracebacks with errors")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        rate = float_flag(args.rate, "--rate", low=0.0, low_open=True) if args.rate is not None else None
        every = int_flag(args.every, "--every", low=1) if args.every is not None else None
        if args.session is not None and not args.session.strip():
            raise UsageError("--session must not be empty")
        out = args.mcap or (args.run if args.run.is_dir() else args.run.parent) / "recording.mcap"
        if not args.run.exists():
            raise UsageError(f"{args.run}: no such run directory (DIR is a teleop-demo or teleop-sim output folder)")
        result = export_run(args.run, out, session=args.session, every=every, rate_hz=rate)
        print(summary_line(result))
        return EXIT_OK

    return run_command(PROG, body, debug=wants_debug(argv))


if __name__ == "__main__":
    raise SystemExit(main())
