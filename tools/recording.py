"""Recordings after the fact: a saved trace as a rerun recording, merging the stations' files,
checking, summarising and reading back a recording.

``teleop-replay`` (:mod:`teleop.tools.replay`) writes a trace's recording with
:func:`record_trace`, ``teleop-demo`` (:mod:`teleop.tools.demo`) joins the daemons'
``local.rrd`` + ``remote.rrd`` (and their later segments) into ``recording.rrd`` with
:func:`merge_recordings`; the tests read recordings back with :func:`summarize_recording`.
The layout and the encoding are the live sinks' own (:mod:`teleop.shared.runtime.telemetry`),
so a replay looks like the live run; everything goes through rerun's public API (the
columnar ``send_columns``, ``rerun.chunk.RrdReader``, the ``rerun rrd merge`` / ``verify`` CLI).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from teleop.shared.core.trace import Schema, flat_width
from teleop.shared.runtime.telemetry.encoder import SideEncoder, send
from teleop.shared.runtime.telemetry.layout import (
    APPLICATION_ID,
    TIMELINE,
    Scenario,
    joint_count,
    recording_id_for,
    scenario_blueprint,
    side_layout,
)
from teleop.shared.runtime.telemetry.viewer import (
    DEFAULT_CONNECT_URL,
    SPAWN_SERVER_MEMORY_LIMIT,
    ViewerSpec,
    disable_analytics,
    has_display,
    rerun_executable,
)

TraceLike = Mapping[str, np.ndarray] | tuple[Mapping[str, np.ndarray], Mapping[str, np.ndarray]]


def split_trace(
    trace: TraceLike, schemas: tuple[Schema, Schema]
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The (local, remote) station views of a merged trace (``teleop.tools.sim.simulate``), or the
    pair itself (``local.npz``, ``remote.npz`` of a demo), keyed by each station's schema
    (``schemas``: the local and remote row schemas).
    A daemon's trace has ``t_scenario`` (station time from the agreed start, what its live
    sink logged) beside ``t`` (its monotonic clock); ``t_scenario`` is used when present."""
    local_schema, remote_schema = schemas
    if isinstance(trace, tuple):
        local, remote = trace
    else:
        local = remote = trace
    views = []
    for view, schema in ((local, local_schema), (remote, remote_schema)):
        if "t" not in view:
            raise ValueError("trace has no 't' column")
        arrays = {name: np.asarray(view[name]) for name, _ in schema if name in view}
        if "t_scenario" in view:  # a daemon's trace: t is its monotonic clock, t_scenario the live sinks' time
            arrays["t"] = np.asarray(view["t_scenario"])
        views.append(arrays)
    return views[0], views[1]


def fit_schema(schema: Schema, arrays: Mapping[str, np.ndarray]) -> Schema:
    """``schema`` with each column's width read off ``arrays`` (a 2-D array (N, w): w, else 1),
    so a trace of an n-joint run (``q_l`` (N, n), ...) is recorded with n joints whatever widths
    ``schema`` was written with; columns absent from ``arrays`` keep their width."""
    out = []
    for name, width in schema:
        if name in arrays:
            a = np.asarray(arrays[name])
            width = int(a.shape[1]) if a.ndim == 2 else 1
        out.append((name, width))
    return tuple(out)


def _arrays_block(schema: Schema, arrays: Mapping[str, np.ndarray]) -> np.ndarray:
    """Rows (N, width) of a schema from column arrays; absent columns are NaN."""
    n = len(arrays["t"])
    block = np.full((n, flat_width(schema)), np.nan)
    col = 0
    for name, width in schema:
        if name in arrays:
            block[:, col : col + width] = np.asarray(arrays[name], dtype=np.float64).reshape(n, width)
        col += width
    return block


def record_trace(
    trace: TraceLike,
    path: str | os.PathLike[str],
    *,
    session: str,
    scenario: Scenario,
    schemas: tuple[Schema, Schema],
    viewer: ViewerSpec | None = None,
    draw_hz: float = 30.0,
    chunk_rows: int = 5000,
) -> Path:
    """Write a trace as a rerun recording (the same entity layout as the live sinks).

    Args:
        trace: the merged arrays of ``teleop.tools.sim.simulate`` (t, q_l, q_r, e_l, ..., f_contact,
            delay_l, delay_r...), or a (local, remote) pair of station traces keyed by
            ``LOCAL_SCHEMA`` / ``REMOTE_SCHEMA`` (each with its own ``t``).
        path: the ``.rrd`` file to write (parents created).
        session: session name (recording id, :func:`recording_id_for`).
        scenario: for the arms, the wall and the scene layout.
        schemas: the (local, remote) stations' row schemas: the column names and their order;
            the widths are the trace's own (:func:`fit_schema`), so an n-joint trace draws n
            joints, which must match the number of links of the scenario's arms.
        viewer: also stream to a viewer (``spawn`` or ``connect``); ``save``/``none``/None: file only.
        draw_hz: scene frames per second.
        chunk_rows: rows per ``send_columns`` call.

    Returns:
        The path written.

    Raises:
        ValueError: the trace's joints do not match the scenario's arms (before anything is written).
    """
    import rerun as r

    local, remote = split_trace(trace, schemas)
    local_schema, remote_schema = fit_schema(schemas[0], local), fit_schema(schemas[1], remote)
    encoders = []
    for side, schema in (("local", local_schema), ("remote", remote_schema)):
        layout = side_layout(side, scenario)
        encoders.append(SideEncoder(side, schema, lengths=layout["lengths"], wall_x=layout["wall_x"],
                                    origin=layout["origin"], draw_hz=draw_hz))  # fmt: skip
    disable_analytics()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    blueprint = scenario_blueprint(scenario, joints=joint_count(local_schema))
    rec = r.RecordingStream(APPLICATION_ID, recording_id=recording_id_for(session), send_properties=True)
    sinks: list[Any] = [r.FileSink(str(out))]
    if viewer is not None and viewer.kind == "spawn":
        if has_display():
            r.spawn(
                memory_limit=viewer.memory_limit,
                server_memory_limit=SPAWN_SERVER_MEMORY_LIMIT,
                connect=False,
                executable_path=rerun_executable(),
                recording=rec,
            )
            sinks.append(r.GrpcSink(DEFAULT_CONNECT_URL))
        else:
            print(f"teleop: --viewer spawn needs a display (DISPLAY/WAYLAND_DISPLAY unset); wrote {out} only",
                  file=sys.stderr)  # fmt: skip
    elif viewer is not None and viewer.kind == "connect":
        sinks.append(r.GrpcSink(viewer.url))
    rec.set_sinks(*sinks, default_blueprint=blueprint)
    rec.send_recording_name(session)
    for enc, view in zip(encoders, (local, remote), strict=True):
        enc.log_static(rec)
        block = _arrays_block(enc.schema, view)
        for start in range(0, len(block), chunk_rows):
            send(rec, enc.columns(block[start : start + chunk_rows]))
    rec.flush(timeout_sec=60.0)
    rec.disconnect()
    return out


def merge_recordings(paths: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str]) -> Path:
    """Join ``.rrd`` files (e.g. ``local.rrd`` + ``remote.rrd`` of one session) into ``out``
    with ``rerun rrd merge``; chunks of the same recording id end up in one recording.
    Written to a temporary file and renamed. Missing inputs are skipped (at least one needed).

    Raises:
        FileNotFoundError: no input exists, or no ``rerun`` executable.
        RuntimeError: the merge failed (its stderr in the message).
    """
    disable_analytics()
    inputs = [str(p) for p in paths if Path(p).is_file()]
    if not inputs:
        raise FileNotFoundError(f"no recording to merge among {[str(p) for p in paths]}")
    cli = rerun_executable()
    if cli is None:
        raise FileNotFoundError("the `rerun` executable (from rerun-sdk) is not installed")
    dst = Path(out)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    proc = subprocess.run(
        [cli, "rrd", "merge", "--continue-on-error", "-o", str(tmp), *inputs],
        capture_output=True,
        text=True,
        timeout=600,
    )
    if proc.returncode != 0 or not tmp.exists():
        tmp.unlink(missing_ok=True)
        raise RuntimeError(f"rerun rrd merge failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
    os.replace(tmp, dst)
    return dst


def verify_recording(path: str | os.PathLike[str]) -> None:
    """``rerun rrd verify``: raises RuntimeError when the file cannot be loaded."""
    disable_analytics()
    cli = rerun_executable()
    if cli is None:
        raise FileNotFoundError("the `rerun` executable (from rerun-sdk) is not installed")
    proc = subprocess.run([cli, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        raise RuntimeError(f"rerun rrd verify {path} failed: {proc.stderr.strip()[-2000:]}")


@dataclass(frozen=True, slots=True)
class EntitySummary:
    """Temporal rows of one entity on ``station_time``: count, first and last time (s)."""

    rows: int
    t_first: float
    t_last: float


def summarize_recording(path: str | os.PathLike[str]) -> dict[str, Any]:
    """What an ``.rrd`` holds: ``{"recordings": [(application_id, recording_id)], "blueprints": n,
    "entities": {path: EntitySummary}}`` (temporal data on ``station_time``, read with
    ``rerun.chunk.RrdReader``)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    recordings = reader.recordings()
    entities: dict[str, list[float]] = {}
    for store in recordings:
        for chunk in reader.stream(store=store):
            if chunk.is_static or TIMELINE not in chunk.timeline_names:
                continue
            batch = chunk.to_record_batch()
            times = batch.column(batch.schema.get_field_index(TIMELINE)).cast("int64").to_numpy()
            if len(times) == 0:
                continue
            acc = entities.setdefault(chunk.entity_path, [0, math.inf, -math.inf])
            acc[0] += len(times)
            acc[1] = min(acc[1], float(times.min()) * 1e-9)
            acc[2] = max(acc[2], float(times.max()) * 1e-9)
    return {
        "recordings": [(s.application_id, s.recording_id) for s in recordings],
        "blueprints": len(reader.blueprints()),
        "entities": {k: EntitySummary(int(v[0]), v[1], v[2]) for k, v in sorted(entities.items())},
    }


def entity_values(path: str | os.PathLike[str], entity: str, component: str) -> list[tuple[float, Any]]:
    """The temporal values of one component of one entity in an ``.rrd``, in time order:
    ``[(station_time s, value as a Python list), ...]``, e.g. ``entity_values(p, "/local/scene/arm",
    "LineStrips2D:strips")`` gives each frame's strips (a list of strips of [x, y] points)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    out: list[tuple[float, Any]] = []
    for store in reader.recordings():
        for chunk in reader.stream(store=store):
            if chunk.is_static or chunk.entity_path != entity or TIMELINE not in chunk.timeline_names:
                continue
            batch = chunk.to_record_batch()
            if component not in batch.schema.names:
                continue
            times = batch.column(batch.schema.get_field_index(TIMELINE)).cast("int64").to_numpy() * 1e-9
            values = batch.column(batch.schema.get_field_index(component)).to_pylist()
            out.extend(zip((float(t) for t in times), values, strict=True))
    return sorted(out, key=lambda tv: tv[0])
