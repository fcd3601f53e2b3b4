"""Live and after-the-fact visualisation with rerun: a batched sink off the tick, and trace recordings.

One recording per session
    Both stations log into the same rerun recording: application id ``"teleop"`` and a
    recording id derived from the session name (:func:`recording_id_for`), so one viewer shows
    both stations on one timeline, ``station_time`` (a duration timeline, seconds, the ``t``
    column of each station's row). In a two-process run with ``--viewer save`` each process
    writes its own file (``DIR/local.rrd``, ``DIR/remote.rrd``) with that same recording id;
    :func:`merge_recordings` joins them into one ``DIR/recording.rrd``.

Entity layout (``S`` is ``local`` or ``remote``)
    Row columns of the station's schema become scalar series, one per joint (or per
    component), logged every tick: a live sink plots :data:`LIVE_SERIES` (q, e, tau, tau_h,
    tau_e, f_contact, setpoint, delay, mode, alpha), :func:`record_trace` every column. The
    side suffix of the column (``_l`` / ``_r``) is dropped from the path; the series keeps the
    paper's name (``q_l``, ``q_r``...) as its legend label:

    * ``/S/q/j1``, ``/S/q/j2``: joint angles q (rad); ``/S/dq/j*`` velocities (rad/s)
    * ``/S/e/j*``: coordination errors e = q_peer(t - T) - q (rad)
    * ``/S/tau/j*``: the law's torque tau_l / tau_r (N m); ``/local/tau_h/j*`` the operator's,
      ``/remote/tau_e/j*`` the environment's (N m)
    * ``/remote/f_contact/x``, ``/y``: wall force on the end effector (N, world frame)
    * ``/S/delay``: emulated delay of the peer sample in use (s); ``/S/mode`` coupling mode code
      (0 waiting, 1 ramping, 2 coupled, 3 holding); ``/S/alpha`` the law's blend weight
    * ``/S/w/j*`` disturbance (N m), ``/S/s/j*`` sliding variable, ``/S/q_peer/j*`` the peer's
      delayed joint angles in use (rad), ``/local/setpoint/j*`` the operator's set-point (rad)
    * ``/S/stats/...``: whatever :meth:`RerunSink.append_stats` was given, nested keys joined
      by ``/``; flat keys go under ``timing/`` (names with late, miss, cost, jitter, overrun,
      tick, cpu) or ``link/`` (the rest: link counters).

    The 2-D scene (decimated to ``draw_hz``) lives under ``/S/scene``:

    * ``/S/scene/arm`` (LineStrips2D base-elbow-tip), ``/S/scene/joints`` (Points2D),
      ``/S/scene/base`` (static base marker with the station's label)
    * ``/local/scene/setpoint``: the operator's set-point drawn as a translucent ghost arm
    * ``/remote/scene/target``: the master's delayed joint angles (q_l_seen) drawn with the
      remote's link lengths, a ghost of what the remote is tracking
    * ``/remote/scene/wall`` (static line), ``/remote/scene/contact`` (Points2D) and
      ``/remote/scene/force`` (Arrows2D, ``force_scale`` m per N), empty out of contact.

Scene placement
    The two arms are drawn side by side in one 2-D scene: the local (master) base at the
    origin, the remote base at ``(local reach + remote reach + 0.2 m, 0)`` (2.6 m for the
    paper's arms; :func:`scene_origin`), so neither arm nor the wall ever overlaps the other
    arm, and each is drawn with its own link lengths. The scene stores ``(x, -y)`` of the arm's
    base frame (x right, y up) plus the base offset, because rerun's 2-D view points y down.

Cost on the tick
    ``append`` is the row deque's own ``append`` (~20 ns). A flusher thread takes the
    buffered rows every ``flush_interval``. :class:`RerunSink` then encodes them in this
    process: each group (scalars, scene, stats) becomes Arrow record batches built straight
    in pyarrow and sent with ``rr.send_record_batch`` (0.6 ms for 21 series of 33 rows,
    against 3.4-5 ms for one ``rr.send_columns`` per series), yielding the GIL between native
    calls. Even so, ~1 ms of Python or rerun work on another thread delays a waking tick
    thread by about that much (measured: tick lateness p99 ~720 us against ~120 us), so the
    daemons use :class:`ProcessSink` (:func:`make_sink`): its flusher only packs the rows
    and writes them to a worker process (``python -m teleop.shared.runtime.telemetry --worker``, under
    SCHED_IDLE) that owns the rerun recording (lateness p99 ~180 us); neither rerun nor
    pyarrow is imported in the station's process. ``tools/bench_telemetry.py`` measures all.

Analytics
    rerun's viewer reports anonymous usage unless its config says otherwise. There is no
    opt-out environment variable in rerun-sdk 0.41 (``FORCE_RERUN_ANALYTICS`` only forces it
    on; it is also off whenever ``CI`` is set). :func:`disable_analytics` runs
    ``rerun analytics disable`` once (it writes ``analytics_enabled: false`` to
    ``~/.config/rerun/analytics.json``) unless that file already says so; every entry point here
    calls it, and ``TELEOP_RERUN_ANALYTICS=keep`` leaves the user's choice alone.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shlex
import shutil
import struct
import subprocess
import sys
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
from teleop.shared.core.trace import Schema, flat_width
from teleop.shared.model.arm import ArmParams, forward_kinematics

if TYPE_CHECKING:
    import rerun as rr
    import rerun.blueprint as rrb

APPLICATION_ID = "teleop"
TIMELINE = "station_time"
SIDES = ("local", "remote")
DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_MEMORY_LIMIT = "25%"
DEFAULT_REMOTE_ORIGIN = (2.6, 0.0)  # m; local reach + remote reach + 0.2 m for the paper's arms
FORCE_SCALE = 0.01  # m of arrow per N of contact force (30 N in contact -> 0.3 m, half a link)
_NAMESPACE = uuid.UUID("5b0f1c1e-7a35-4c1e-9d55-0e1e0b7e1e0a")  # fixed: session -> recording id

ViewerKind = Literal["spawn", "connect", "save", "none"]


class _SideLike(Protocol):
    @property
    def arm(self) -> ArmParams: ...


class _WallLike(Protocol):
    @property
    def x(self) -> float: ...


class Scenario(Protocol):
    """What this module reads of a :class:`teleop.shared.core.scenario.Scenario` (typed structurally, so
    the core does not import the scenario loader)."""

    @property
    def local(self) -> _SideLike: ...
    @property
    def remote(self) -> _SideLike: ...
    @property
    def wall(self) -> _WallLike | None: ...


DEFAULT_SEGMENT_MB = 256.0
"""A save file is closed and a new segment begun beyond this size (MiB)."""
DEFAULT_WORKER_MB = 400.0
"""A telemetry worker whose memory passes this (MiB) is replaced by a fresh one."""
DEFAULT_MAX_DISK_MB = 1024.0
"""Save files of one station beyond this (MiB, all segments) lose their oldest segments."""
ROTATION_CHECK_S = 2.0

#: Buffer of a spawned viewer's embedded gRPC server (rerun's default is 1 GiB; the viewer's
#: own store is bounded by ``--viewer spawn=LIMIT``). tools/bench_viewer.py measures both.
SPAWN_SERVER_MEMORY_LIMIT = "200MB"

# Colours (RGB): the paper's figures use one colour per station.
COLORS: dict[str, tuple[int, int, int]] = {
    "local": (31, 119, 180),
    "remote": (255, 127, 14),
    "tau_h": (44, 160, 44),
    "tau_e": (214, 39, 40),
    "setpoint": (120, 120, 120),
    "wall": (90, 90, 90),
    "force": (214, 39, 40),
}
_GENERIC = {"q", "dq", "e", "tau", "w", "s", "delay", "mode", "alpha"}
LIVE_SERIES = frozenset(
    {"q_l", "q_r", "e_l", "e_r", "tau_l", "tau_r", "tau_h", "tau_e", "f_contact", "setpoint"}
    | {"delay_l", "delay_r", "mode_l", "mode_r", "alpha_l", "alpha_r"}
)
"""Row columns a live sink plots by default (each series costs the flusher ~10-20 us per send);
``series=None`` plots every column (what :func:`record_trace` does)."""
_VECTOR_COLUMNS = {"f_contact"}  # world-frame vectors: components x, y instead of joints


# --------------------------------------------------------------------------------------------
# analytics


_analytics_done = False


def rerun_executable() -> str | None:
    """The ``rerun`` executable of this interpreter's environment, else the one on PATH."""
    here = Path(sys.executable).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    if here.exists():
        return str(here)
    return shutil.which("rerun")


def rerun_command(*args: str | os.PathLike[str]) -> str:
    """The rerun CLI with ``args`` as a shell command that works as printed from this directory.

    This environment's ``rerun`` (relative to the working directory when below it, e.g.
    ``.venv/bin/rerun``: a venv's bin is often not on PATH), else ``rerun`` on PATH, else
    ``python -m rerun`` with this interpreter.
    """
    here = Path(sys.executable).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    if here.exists():
        rel = os.path.relpath(here)
        exe = [rel if not rel.startswith("..") and os.sep in rel else str(here.absolute())]
    elif shutil.which("rerun"):
        exe = ["rerun"]
    else:
        exe = [sys.executable, "-m", "rerun"]
    return shlex.join([*exe, *(os.fspath(a) for a in args)])


def viewer_hints(path: str | os.PathLike[str]) -> list[str]:
    """How to look at the recording ``path``: in the native viewer, or, on a machine without a
    display, in a browser through the viewer's own web server (forward ports 9090 and 9876 over
    ssh to view it from another machine)."""
    return [
        f"open it with: {rerun_command(path)}",
        f"without a display: {rerun_command('--serve-web', path)}, then browse to the 'connect at' address it logs",
        "  (http://127.0.0.1:9090/?url=...; from another machine: ssh -L 9090:127.0.0.1:9090 -L 9876:127.0.0.1:9876 HOST)",
    ]


def _analytics_config_path() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "rerun" / "analytics.json"


def disable_analytics() -> bool:
    """Turn rerun's usage reporting off (once per process); True when it is off afterwards.

    Runs ``rerun analytics disable`` unless ``~/.config/rerun/analytics.json`` already has
    ``analytics_enabled: false``. Set ``TELEOP_RERUN_ANALYTICS=keep`` to skip this.
    """
    global _analytics_done
    if os.environ.get("TELEOP_RERUN_ANALYTICS", "").lower() == "keep":
        return False
    if _analytics_done:
        return True
    try:
        if json.loads(_analytics_config_path().read_text()).get("analytics_enabled") is False:
            _analytics_done = True
            return True
    except (OSError, ValueError, AttributeError):
        pass
    cli = rerun_executable()
    if cli is None:
        return False
    try:
        subprocess.run([cli, "analytics", "disable"], capture_output=True, timeout=30, check=True)
    except (OSError, subprocess.SubprocessError):
        return False
    _analytics_done = True
    return True


# --------------------------------------------------------------------------------------------
# viewer option


_MEMORY_RE = re.compile(r"^\d+(\.\d+)?\s*(%|[kKMGT]i?B|B)?$")


@dataclass(frozen=True, slots=True)
class ViewerSpec:
    """Where a recording goes (the ``--viewer`` option).

    Attributes:
        kind: ``"spawn"`` (start the native viewer), ``"connect"`` (a viewer or ``rerun
            --serve-grpc`` elsewhere), ``"save"`` (an ``.rrd`` file) or ``"none"``.
        url: the gRPC URL for ``connect`` (``rerun+http://HOST:PORT/proxy``).
        path: for ``save``: an ``.rrd`` file, or a directory that receives ``<side>.rrd``;
            None lets the caller choose (:meth:`resolve` with ``out_dir``).
        memory_limit: the spawned viewer's memory limit (``"25%"`` of RAM, ``"2GB"``...).
    """

    kind: ViewerKind
    url: str = DEFAULT_CONNECT_URL
    path: Path | None = None
    memory_limit: str = DEFAULT_MEMORY_LIMIT

    def __str__(self) -> str:
        if self.kind == "spawn":
            return "spawn" if self.memory_limit == DEFAULT_MEMORY_LIMIT else f"spawn={self.memory_limit}"
        if self.kind == "connect":
            return "connect" if self.url == DEFAULT_CONNECT_URL else f"connect={self.url}"
        if self.kind == "save":
            return "save" if self.path is None else f"save={self.path}"
        return "none"

    def save_path(self, side: str, out_dir: str | os.PathLike[str] | None = None) -> Path:
        """The ``.rrd`` file of ``side`` for a ``save`` spec: the given file, ``DIR/<side>.rrd``
        for a directory, else ``out_dir/<side>.rrd`` (current directory when None)."""
        if self.path is not None:
            return self.path if self.path.suffix == ".rrd" else self.path / f"{side}.rrd"
        return Path(out_dir if out_dir is not None else ".") / f"{side}.rrd"

    def resolve(
        self,
        *,
        side: str,
        out_dir: str | os.PathLike[str] | None = None,
        env: Mapping[str, str] | None = None,
        warn: Callable[[str], None] | None = None,
    ) -> ViewerSpec:
        """The spec to use now: ``save`` gets its file path; ``spawn`` without a display
        (Linux: neither ``DISPLAY`` nor ``WAYLAND_DISPLAY``) falls back, with a message, to
        ``save`` into ``out_dir`` when one is given, else to ``none``."""
        say = warn if warn is not None else _stderr
        if self.kind == "save":
            return replace(self, path=self.save_path(side, out_dir))
        if self.kind == "spawn" and not has_display(env):
            if out_dir is not None:
                path = Path(out_dir) / f"{side}.rrd"
                say(
                    f"teleop: --viewer spawn needs a display, but neither DISPLAY nor WAYLAND_DISPLAY is set; "
                    f"saving the {side} recording to {path} instead (open it with `{rerun_command(path)}`, "
                    f"or use --viewer connect=URL with a viewer elsewhere)"
                )
                return ViewerSpec("save", path=path)
            say(
                "teleop: --viewer spawn needs a display, but neither DISPLAY nor WAYLAND_DISPLAY is set; "
                f"the {side} station's telemetry is off (use --viewer save=DIR or --viewer connect=URL)"
            )
            return ViewerSpec("none")
        return self


def has_display(env: Mapping[str, str] | None = None) -> bool:
    """Whether a native window can open: always off Linux, else DISPLAY or WAYLAND_DISPLAY set."""
    e = os.environ if env is None else env
    if not sys.platform.startswith("linux"):
        return True
    return bool(e.get("DISPLAY") or e.get("WAYLAND_DISPLAY"))


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


_VIEWER_HELP = "expected spawn[=MEMORY_LIMIT], connect[=URL], save[=PATH] or none"


def parse_viewer(text: str) -> ViewerSpec:
    """Parse a ``--viewer`` value.

    * ``spawn`` / ``spawn=25%`` / ``spawn=2GB``: the native viewer with that memory limit
      (default 25% of RAM);
    * ``connect`` / ``connect=rerun+http://HOST:9876/proxy`` / ``connect=HOST:PORT``;
    * ``save`` / ``save=FILE.rrd`` / ``save=DIR`` (``DIR/<side>.rrd``);
    * ``none`` (also ``off``).

    Raises:
        ValueError: naming the option and what was wrong.
    """
    raw = text.strip()
    kind, sep, value = raw.partition("=")
    kind = kind.strip().lower()
    value = value.strip()
    if sep and not value:
        raise ValueError(f"--viewer {raw!r}: empty value after '='; {_VIEWER_HELP}")
    if kind in ("none", "off"):
        if sep:
            raise ValueError(f"--viewer {raw!r}: 'none' takes no value; {_VIEWER_HELP}")
        return ViewerSpec("none")
    if kind == "spawn":
        if not sep:
            return ViewerSpec("spawn")
        if not _MEMORY_RE.match(value):
            raise ValueError(
                f"--viewer {raw!r}: bad memory limit {value!r} for spawn (use e.g. spawn=25% or spawn=2GB)"
            )
        if value.endswith("%") and not 0.0 < float(value[:-1]) <= 100.0:
            raise ValueError(f"--viewer {raw!r}: memory limit {value!r} must be in (0, 100]%")
        return ViewerSpec("spawn", memory_limit=value.replace(" ", ""))
    if kind == "connect":
        if not sep:
            return ViewerSpec("connect")
        return ViewerSpec("connect", url=_grpc_url(value, raw))
    if kind == "save":
        if not sep:
            return ViewerSpec("save")
        path = Path(value)
        if path.suffix not in ("", ".rrd"):
            raise ValueError(f"--viewer {raw!r}: save=PATH must be an .rrd file or a directory, got {value!r}")
        return ViewerSpec("save", path=path)
    raise ValueError(f"--viewer {raw!r}: unknown option {kind!r}; {_VIEWER_HELP}")


def _grpc_url(value: str, raw: str) -> str:
    if "://" not in value:  # HOST:PORT or HOST
        host, _, port = value.partition(":")
        if not host or (port and not port.isdigit()):
            raise ValueError(f"--viewer {raw!r}: connect=HOST:PORT needs a host and a numeric port")
        return f"rerun+http://{host}:{port or 9876}/proxy"
    scheme, _, rest = value.partition("://")
    if scheme not in ("rerun", "rerun+http", "rerun+https") or not rest or rest.startswith("/"):
        raise ValueError(f"--viewer {raw!r}: connect URL must look like rerun+http://HOST:9876/proxy, got {value!r}")
    return value


# --------------------------------------------------------------------------------------------
# identities, layout helpers


def recording_id_for(session: str) -> str:
    """The recording id (a UUID string) of a session name; the same in every process."""
    if not session:
        raise ValueError("session name must not be empty")
    return str(uuid.uuid5(_NAMESPACE, session))


def scene_origin(side: str, local_arm: ArmParams, remote_arm: ArmParams) -> tuple[float, float]:
    """Where ``side``'s base sits in the shared 2-D scene (m): local at 0, remote to its right."""
    _check_side(side)
    if side == "local":
        return (0.0, 0.0)
    return (round(local_arm.reach + remote_arm.reach + 0.2, 6), 0.0)


def scene_bounds(
    local_arm: ArmParams, remote_arm: ArmParams, remote_origin: tuple[float, float] | None = None
) -> tuple[tuple[float, float], tuple[float, float]]:
    """Visible x and y ranges of the scene (scene units: y down) holding both arms' workspaces."""
    ox = (remote_origin or scene_origin("remote", local_arm, remote_arm))[0]
    reach = max(local_arm.reach, remote_arm.reach)
    return (-local_arm.reach - 0.1, ox + remote_arm.reach + 0.1), (-reach - 0.15, 0.35)


def _check_side(side: str) -> None:
    if side not in SIDES:
        raise ValueError(f"side must be 'local' or 'remote', got {side!r}")


def _entity_base(name: str) -> str:
    """Path part of a row column: the side suffix dropped (q_l -> q), q_r_seen -> q_peer."""
    if name.endswith("_seen"):
        return name[: -len("_seen")].rsplit("_", 1)[0] + "_peer"
    stem, _, suffix = name.rpartition("_")
    if suffix in ("l", "r") and stem in _GENERIC:
        return stem
    return name


def series_paths(side: str, schema: Schema, columns: Collection[str] | None = None) -> list[tuple[str, str, int, int]]:
    """The scalar series of a schema: (entity path, column name, column index in the row, joint),
    for the row columns in ``columns`` (all but ``t`` when None)."""
    out = []
    col = 0
    for name, width in schema:
        if name == "t" or (columns is not None and name not in columns):
            col += width
            continue
        base = f"/{side}/{_entity_base(name)}"
        if width == 1:
            out.append((base, name, col, 0))
        else:
            labels = ("x", "y") if name in _VECTOR_COLUMNS and width == 2 else [f"j{j + 1}" for j in range(width)]
            for j in range(width):
                out.append((f"{base}/{labels[j]}", name, col + j, j))
        col += width
    return out


def _series_color(side: str, name: str) -> tuple[int, int, int]:
    if name in COLORS:
        return COLORS[name]
    if name.startswith("setpoint"):
        return COLORS["setpoint"]
    return COLORS[side]


# --------------------------------------------------------------------------------------------
# encoding rows into Arrow record batches (one send per group instead of one per entity)


def _rr() -> Any:
    import rerun

    return rerun


def _index_field() -> Any:
    import pyarrow as pa

    return pa.field(
        TIMELINE, pa.duration("ns"), metadata={b"rerun:kind": b"index", b"rerun:index_name": TIMELINE.encode()}
    )


def _scalar_field(path: str) -> Any:
    import pyarrow as pa

    return pa.field(
        f"{path}:Scalars:scalars",
        pa.list_(pa.float64()),
        metadata={
            b"rerun:kind": b"data",
            b"rerun:entity_path": path.encode(),
            b"rerun:archetype": b"rerun.archetypes.Scalars",
            b"rerun:component": b"Scalars:scalars",
            b"rerun:component_type": b"rerun.components.Scalar",
        },
    )


def _times(t: np.ndarray) -> Any:
    import pyarrow as pa

    return pa.array(np.round(np.asarray(t, dtype=np.float64) * 1e9).astype("timedelta64[ns]"), pa.duration("ns"))


class _Kinds:
    """Arrow types and descriptors of the drawn components, taken once from rerun itself, so
    the scene columns can be built straight in pyarrow (rerun's ``.columns()`` helpers cost
    ~50-100 us a call)."""

    _cache: dict[str, tuple[Any, dict[bytes, bytes]]] | None = None

    @classmethod
    def get(cls, component: str) -> tuple[Any, dict[bytes, bytes]]:
        if cls._cache is None:
            r = _rr()
            cache = {}
            for columns in (
                r.LineStrips2D.columns(strips=[[(0.0, 0.0), (1.0, 1.0)]]),
                r.Points2D.columns(positions=[(0.0, 0.0)]),
                r.Arrows2D.columns(vectors=[(1.0, 0.0)], origins=[(0.0, 0.0)]),
            ):
                for column in columns:
                    d = column.component_descriptor()
                    meta = {b"rerun:kind": b"data", b"rerun:component": d.component.encode()}
                    if d.archetype:
                        meta[b"rerun:archetype"] = d.archetype.encode()
                    if d.component_type:
                        meta[b"rerun:component_type"] = d.component_type.encode()
                    cache[d.component] = (column.as_arrow_array().type, meta)
            cls._cache = cache
        return cls._cache[component]


def _offsets(lengths: np.ndarray) -> Any:
    import pyarrow as pa

    out = np.zeros(len(lengths) + 1, dtype=np.int32)
    np.cumsum(lengths, out=out[1:])
    return pa.array(out)


def _vec2(xy: np.ndarray, type_: Any) -> Any:
    """A FixedSizeList<float32>[2] array of rerun's exact type from points (P, 2)."""
    import pyarrow as pa

    flat = np.ascontiguousarray(np.asarray(xy, dtype=np.float32).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, type_.value_type), type=type_)


def _field_for(path: str, component: str) -> tuple[Any, Any]:
    import pyarrow as pa

    type_, meta = _Kinds.get(component)
    return pa.field(f"{path}:{component}", type_, metadata={**meta, b"rerun:entity_path": path.encode()}), type_


def _strips_column(path: str, strips: np.ndarray, lengths: np.ndarray) -> tuple[Any, Any]:
    """LineStrips2D:strips with ``lengths[i]`` (0 or more) strips at row i; ``strips`` is
    (total strips, points per strip, 2). Built straight in pyarrow with rerun's types."""
    import pyarrow as pa

    field, type_ = _field_for(path, "LineStrips2D:strips")
    strip_t = type_.value_type
    m, k = (strips.shape[0], strips.shape[1]) if strips.size else (0, 0)
    points = _vec2(strips.reshape(-1, 2), strip_t.value_type)
    per_strip = pa.ListArray.from_arrays(_offsets(np.full(m, k)), points, type=strip_t)
    return field, pa.ListArray.from_arrays(_offsets(lengths), per_strip, type=type_)


def _vec2_column(path: str, component: str, xy: np.ndarray, lengths: np.ndarray) -> tuple[Any, Any]:
    """A list-of-Vec2 component (Points2D:positions, Arrows2D:vectors / origins) by row."""
    import pyarrow as pa

    field, type_ = _field_for(path, component)
    values = _vec2(np.reshape(xy, (-1, 2)), type_.value_type)
    return field, pa.ListArray.from_arrays(_offsets(lengths), values, type=type_)


def _batch(t: np.ndarray, pairs: Sequence[tuple[Any, Any]]) -> Any:
    import pyarrow as pa

    fields = [_index_field()] + [f for f, _ in pairs]
    return pa.RecordBatch.from_arrays([_times(t)] + [a for _, a in pairs], schema=pa.schema(fields))


def _scalar_list(values: np.ndarray) -> Any:
    """A Scalars component column: one single-value list per row, null where not finite
    (nothing logged at that time; rerun rejects null values inside a list)."""
    import pyarrow as pa

    values = np.ascontiguousarray(values, dtype=np.float64)
    bad = ~np.isfinite(values)
    if not bad.any():
        return pa.ListArray.from_arrays(pa.array(np.arange(len(values) + 1, dtype=np.int32)), pa.array(values))
    offsets = np.zeros(len(values) + 1, dtype=np.int32)
    np.cumsum(~bad, out=offsets[1:])
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(values[~bad]), mask=pa.array(bad))


class SideEncoder:
    """Turns one station's column arrays into rerun record batches (the layout of the module doc).

    Pure apart from ``_last_frame`` (the draw decimation state), so the live sink and
    :func:`record_trace` draw the same thing.
    """

    def __init__(
        self,
        side: str,
        schema: Schema,
        *,
        arm: ArmParams,
        wall_x: float | None,
        origin: tuple[float, float] | None = None,
        draw_hz: float = 30.0,
        force_scale: float = FORCE_SCALE,
        series: Collection[str] | None = None,
    ) -> None:
        _check_side(side)
        if not (draw_hz > 0.0 and math.isfinite(draw_hz)):
            raise ValueError(f"draw_hz must be finite and > 0, got {draw_hz}")
        self.side = side
        self.schema = schema
        self.arm = arm
        self.wall_x = wall_x
        self.origin = origin if origin is not None else ((0.0, 0.0) if side == "local" else DEFAULT_REMOTE_ORIGIN)
        self.draw_hz = draw_hz
        self.force_scale = force_scale
        self.series = series_paths(side, schema, series)
        self._cols = np.array([col for _, _, col, _ in self.series], dtype=np.int64)
        self.names = {name for name, _ in schema}
        self.q_col = "q_l" if side == "local" else "q_r"
        self.ghost_col = "setpoint" if side == "local" else "q_l_seen"
        self._scalar_fields = [_scalar_field(path) for path, *_ in self.series]
        self._last_frame: float | None = None

    # -- static part ----------------------------------------------------------------------

    def log_static(self, rec: rr.RecordingStream) -> None:
        """Series names and colours, scene styles, the base marker and the wall (static)."""
        r = _rr()
        for path, name, _, j in self.series:
            label = f"{name} {'xy'[j]}" if name in _VECTOR_COLUMNS else name
            color = _series_color(self.side, name)
            if name in _VECTOR_COLUMNS and j == 1:
                color = tuple(int(0.55 * v) for v in color)  # type: ignore[assignment]
            rec.log(path, r.SeriesLines(names=label, colors=[color], widths=1.5), static=True)
        c = COLORS[self.side]
        pre = f"/{self.side}/scene"
        ox, oy = self.origin
        rec.log(f"{pre}/arm", r.LineStrips2D.from_fields(colors=[c], radii=[0.015], draw_order=[20.0]), static=True)
        rec.log(f"{pre}/joints", r.Points2D.from_fields(colors=[c], radii=[0.03], draw_order=[30.0]), static=True)
        label = "local (master)" if self.side == "local" else "remote"
        rec.log(
            f"{pre}/base",
            r.LineStrips2D(
                [[(ox - 0.15, oy), (ox + 0.15, oy)]],
                colors=[COLORS["wall"]],
                radii=[0.01],
                labels=[label],
                show_labels=True,
            ),
            static=True,
        )
        ghost = (*c, 90) if self.side == "remote" else (*COLORS["setpoint"], 110)
        rec.log(
            f"{pre}/{'setpoint' if self.side == 'local' else 'target'}",
            r.LineStrips2D.from_fields(colors=[ghost], radii=[0.012], draw_order=[10.0]),
            static=True,
        )
        if self.side == "remote":
            if self.wall_x is not None:
                x = ox + self.wall_x
                top = oy - self.arm.reach - 0.1
                rec.log(
                    f"{pre}/wall",
                    r.LineStrips2D([[(x, oy + 0.3), (x, top)]], colors=[(*COLORS["wall"], 160)], radii=[0.02]),
                    r.Points2D(
                        [(x, top)], radii=[0.001], labels=["wall (collides with the end effector)"], show_labels=True
                    ),
                    static=True,
                )
            rec.log(f"{pre}/contact", r.Points2D.from_fields(colors=[COLORS["force"]], radii=[0.035]), static=True)
            rec.log(f"{pre}/force", r.Arrows2D.from_fields(colors=[COLORS["force"]], radii=[0.012]), static=True)

    # -- per batch ------------------------------------------------------------------------

    def scalar_batches(self, block: np.ndarray, *, group: int = 0) -> list[Any]:
        """Record batches of the scalar series for rows ``block`` (N, row width): one batch, or
        batches of ``group`` series each (smaller native calls, see :class:`RerunSink`)."""
        import pyarrow as pa

        n = len(block)
        sub = np.ascontiguousarray(block[:, self._cols].T)  # (series, N): each row contiguous
        finite = np.isfinite(sub).all(axis=1)
        offsets = pa.array(np.arange(n + 1, dtype=np.int32))  # one value per row, shared
        times = _times(block[:, 0])
        arrays = []
        for i in range(len(sub)):
            if finite[i]:
                arrays.append(pa.ListArray.from_arrays(offsets, pa.array(sub[i])))
            else:
                arrays.append(_scalar_list(sub[i]))
        size = group if group > 0 else max(len(arrays), 1)
        index = _index_field()
        out = []
        for start in range(0, len(arrays), size):
            fields = self._scalar_fields[start : start + size]
            out.append(
                pa.RecordBatch.from_arrays([times] + arrays[start : start + size], schema=pa.schema([index] + fields))
            )
        return out

    def scalar_batch(self, block: np.ndarray) -> Any:
        """One record batch of every scalar series for rows ``block`` (N, row width)."""
        return self.scalar_batches(block)[0]

    def frames(self, t: np.ndarray) -> np.ndarray:
        """Indices of the rows drawn at ``draw_hz``: the first row of each new 1/draw_hz slot."""
        if len(t) == 0:
            return np.zeros(0, dtype=np.int64)
        slot = np.floor(np.asarray(t) * self.draw_hz)
        prev = np.empty_like(slot)
        prev[0] = self._last_frame if self._last_frame is not None else -np.inf
        prev[1:] = slot[:-1]
        self._last_frame = float(slot[-1])
        return np.nonzero(slot != prev)[0]

    def _arm_xy(self, q: np.ndarray) -> np.ndarray:
        """Scene points (N, 3, 2) base, elbow, tip of joint angles q (N, 2), via forward_kinematics."""
        ox, oy = self.origin
        out = np.empty((len(q), 3, 2))
        for i, (a, b) in enumerate(q):
            (x1, y1), (x2, y2) = forward_kinematics(self.arm, (float(a), float(b)))
            out[i] = ((ox, oy), (ox + x1, oy - y1), (ox + x2, oy - y2))
        return out

    def scene_batch(self, arrays: Mapping[str, np.ndarray]) -> Any | None:
        """The 2-D scene of the rows picked by :meth:`frames`, or None when none is due."""
        if self.q_col not in arrays:
            return None
        t = arrays["t"]
        idx = self.frames(t)
        if len(idx) == 0:
            return None
        pre = f"/{self.side}/scene"
        q = np.asarray(arrays[self.q_col][idx], dtype=np.float64)
        good = np.isfinite(q).all(axis=1)
        arm = self._arm_xy(q[good])
        ones = np.asarray(good, dtype=np.int64)
        pairs = [
            _strips_column(f"{pre}/arm", arm, ones),
            _vec2_column(f"{pre}/joints", "Points2D:positions", arm, 3 * ones),
        ]
        if self.ghost_col in arrays:
            g = np.asarray(arrays[self.ghost_col][idx], dtype=np.float64)
            ok = np.isfinite(g).all(axis=1)
            name = "setpoint" if self.side == "local" else "target"
            pairs.append(_strips_column(f"{pre}/{name}", self._arm_xy(g[ok]), np.asarray(ok, dtype=np.int64)))
        if self.side == "remote" and "f_contact" in arrays:
            f = np.asarray(arrays["f_contact"][idx], dtype=np.float64)
            touch = good & np.isfinite(f).all(axis=1) & ((f[:, 0] != 0.0) | (f[:, 1] != 0.0))
            tips = self._arm_xy(q[touch])[:, 2, :] if touch.any() else np.zeros((0, 2))
            where = tips.copy()
            if self.wall_x is not None:
                where[:, 0] = self.origin[0] + self.wall_x
            vectors = f[touch] * np.array([self.force_scale, -self.force_scale])
            n_touch = np.asarray(touch, dtype=np.int64)
            pairs.append(_vec2_column(f"{pre}/contact", "Points2D:positions", where, n_touch))
            pairs.append(_vec2_column(f"{pre}/force", "Arrows2D:origins", where, n_touch))
            pairs.append(_vec2_column(f"{pre}/force", "Arrows2D:vectors", vectors, n_touch))
        return _batch(t[idx], pairs)

    def batches(self, block: np.ndarray, *, group: int = 0) -> list[Any]:
        """Record batches (scalars every row, scene at draw_hz) of a block of rows (N, width)."""
        if len(block) == 0:
            return []
        out = self.scalar_batches(block, group=group)
        scene = self.scene_batch(_block_arrays(self.schema, block))
        if scene is not None:
            out.append(scene)
        return out

    def stats_batch(self, stats: Sequence[tuple[float, Mapping[str, Any]]]) -> Any | None:
        """One record batch of ``/S/stats/...`` series from (t, nested mapping) samples."""
        import pyarrow as pa

        if not stats:
            return None
        flat = [(t, {_stats_key(k): v for k, v in _flatten(d).items()}) for t, d in stats]
        keys: dict[str, None] = {}
        for _, d in flat:
            keys.update(dict.fromkeys(d))
        if not keys:
            return None
        t = np.array([s[0] for s in flat], dtype=np.float64)
        pairs = []
        for key in keys:
            values = np.array([d.get(key, math.nan) for _, d in flat], dtype=np.float64)
            path = f"/{self.side}/stats/{key}"
            pairs.append((_scalar_field(path), _scalar_list(values)))
        return pa.RecordBatch.from_arrays(
            [_times(t)] + [a for _, a in pairs], schema=pa.schema([_index_field()] + [f for f, _ in pairs])
        )


_TIMING_RE = re.compile(r"late|miss|cost|jitter|overrun|tick|cpu")


def _stats_key(key: str) -> str:
    """Top-level stats keys are grouped: timing-like names (late, missed, cost, jitter,
    overrun, tick, cpu) under ``timing/``, the rest (link counters) under ``link/``; nested
    keys keep their own first level."""
    if "/" in key:
        return key
    return ("timing/" if _TIMING_RE.search(key) else "link/") + key


def _block_arrays(schema: Schema, block: np.ndarray) -> dict[str, np.ndarray]:
    """Column views of a row block (N, width): width-1 columns (N,), wider ones (N, width)."""
    out: dict[str, np.ndarray] = {}
    col = 0
    for name, w in schema:
        out[name] = block[:, col] if w == 1 else block[:, col : col + w]
        col += w
    return out


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, float]:
    """Numeric leaves of a nested mapping, keys joined by '/' (each part escaped for rerun)."""
    out: dict[str, float] = {}
    for k, v in d.items():
        part = re.sub(r"[^A-Za-z0-9_./\-]", "_", str(k)).strip("/") or "_"
        key = f"{prefix}/{part}" if prefix else part
        if isinstance(v, Mapping):
            out.update(_flatten(v, key))
        elif isinstance(v, bool):
            out[key] = 1.0 if v else 0.0
        elif isinstance(v, int | float):
            out[key] = float(v)
    return out


# --------------------------------------------------------------------------------------------
# blueprint


def default_blueprint(
    *,
    bounds: tuple[tuple[float, float], tuple[float, float]] | None = None,
) -> rrb.Blueprint:
    """The viewer layout, after the paper's figures.

    Top: the 2-D scene (master left, remote and wall right), delays and contact force, and
    tabs of coupling mode, tick lateness and link counters. Bottom: the paper's figures as a
    2 x 3 grid, columns joint angles / coordination errors / torques, rows joint 1 / joint 2,
    the local and remote series together in each panel.
    """
    import rerun.blueprint as rrb

    if bounds is None:
        from teleop.shared.model.arm import LOCAL_ARM, REMOTE_ARM

        bounds = scene_bounds(LOCAL_ARM, REMOTE_ARM, DEFAULT_REMOTE_ORIGIN)
    (x0, x1), (y0, y1) = bounds
    scene = rrb.Spatial2DView(
        name="scene: master (left), remote and wall (right)",
        origin="/",
        contents=["/local/scene/**", "/remote/scene/**"],
        visual_bounds=rrb.VisualBounds2D(x_range=[x0, x1], y_range=[y0, y1]),
    )

    def ts(name: str, contents: list[str]) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(name=name, origin="/", contents=contents)

    figures = (
        ("joint angle {j} (rad)", ["/local/q/j{j}", "/remote/q/j{j}", "/local/setpoint/j{j}"]),
        ("coordination error {j} (rad)", ["/local/e/j{j}", "/remote/e/j{j}"]),
        ("torque {j} (N m)", ["/local/tau/j{j}", "/local/tau_h/j{j}", "/remote/tau/j{j}", "/remote/tau_e/j{j}"]),
    )
    grid = [ts(title.format(j=j), [p.format(j=j) for p in parts]) for j in (1, 2) for title, parts in figures]
    top = rrb.Horizontal(
        scene,
        rrb.Vertical(
            ts("delays (s)", ["/local/delay", "/remote/delay"]),
            ts("contact force on the end effector (N)", ["/remote/f_contact/**"]),
        ),
        rrb.Tabs(
            ts("coupling mode / alpha", ["/local/mode", "/remote/mode", "/local/alpha", "/remote/alpha"]),
            ts("tick lateness", ["/local/stats/timing/**", "/remote/stats/timing/**"]),
            ts(
                "link counters",
                ["+ /local/stats/**", "+ /remote/stats/**", "- /local/stats/timing/**", "- /remote/stats/timing/**"],
            ),
        ),
        column_shares=[3, 1.4, 1.2],
    )
    return rrb.Blueprint(
        rrb.Vertical(top, rrb.Grid(*grid, grid_columns=3), row_shares=[1, 1.5]),
        rrb.TimePanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
    )


def scenario_blueprint(scenario: Scenario) -> rrb.Blueprint:
    """:func:`default_blueprint` with the scene bounds of a scenario's arms."""
    return default_blueprint(bounds=scene_bounds(scenario.local.arm, scenario.remote.arm))


# --------------------------------------------------------------------------------------------
# the live sinks


def _attach(
    rec: rr.RecordingStream, spec: ViewerSpec, blueprint: rrb.Blueprint, side: str, warn: Callable[[str], None]
) -> ViewerSpec:
    """Connect ``rec`` to the viewer of ``spec`` (already resolved); returns what was done."""
    if spec.kind == "save":
        assert spec.path is not None
        spec.path.parent.mkdir(parents=True, exist_ok=True)
        rec.save(spec.path, default_blueprint=blueprint)
    elif spec.kind == "connect":
        rec.connect_grpc(spec.url, default_blueprint=blueprint)
    elif spec.kind == "spawn":
        try:
            _rr().spawn(
                memory_limit=spec.memory_limit,
                server_memory_limit=SPAWN_SERVER_MEMORY_LIMIT,
                executable_path=rerun_executable(),
                default_blueprint=blueprint,
                recording=rec,
            )
        except Exception as exc:  # no rerun executable, viewer failed to start
            warn(f"teleop: --viewer spawn failed for the {side} station ({exc}); telemetry is off")
            return ViewerSpec("none")
    return spec


def _discard(row: tuple[float, ...]) -> None:
    return None


class _BufferedSink:
    """What both sinks share: the tick-side buffers, the flusher thread, the close protocol.

    ``append`` is bound to the row deque's own ``append`` (~0.05-0.1 us, no lock: deque
    appends and pops are atomic); the flusher thread drains the deque every
    ``flush_interval`` and hands the rows to :meth:`_send`.
    """

    def __init__(
        self,
        side: str,
        session: str,
        schema: Schema,
        *,
        flush_interval: float,
        max_buffer: int,
        warn: Callable[[str], None] | None,
    ) -> None:
        _check_side(side)
        if not schema or schema[0][0] != "t":
            raise ValueError("schema must start with the time column 't'")
        if not (flush_interval > 0.0 and math.isfinite(flush_interval)):
            raise ValueError(f"flush_interval must be finite and > 0 s, got {flush_interval}")
        self.side = side
        self.session = session
        self.schema = schema
        self.width = flat_width(schema)
        self.flush_interval = flush_interval
        self.recording_id = recording_id_for(session)
        self._warn = warn if warn is not None else _stderr
        self._rows: deque[tuple[float, ...]] = deque(maxlen=max_buffer)
        self._stats: deque[tuple[float, Mapping[str, Any]]] = deque(maxlen=max_buffer)
        self._stop = threading.Event()
        self._lock = threading.Lock()  # one flush at a time (thread vs close)
        self._thread: threading.Thread | None = None
        self._open = False
        self._errors = 0
        self.problems: list[str] = []  # what went wrong, one line each (the daemon reports them)
        self.append: Callable[[tuple[float, ...]], None] = _discard
        self.rows_sent = 0
        self.flushes = 0
        self.flush_s_total = 0.0  # time the flusher spent per flush, summed (s)
        self.flush_s_max = 0.0

    def _start(self, background: bool = True) -> None:
        self._open = True
        self.append = self._rows.append
        if background:
            self._thread = threading.Thread(target=self._run, name=f"rerun-sink-{self.side}", daemon=True)
            self._thread.start()

    @property
    def enabled(self) -> bool:
        """Whether data goes anywhere (False for ``none``, a failed spawn, a closed sink)."""
        return self._open

    def append_stats(self, t: float, stats: Mapping[str, Any]) -> None:
        """Queue station statistics at station time ``t`` (s): a (nested) mapping whose numeric
        leaves become ``/S/stats/<key/...>`` series (strings are skipped). Any rate."""
        if self._open:
            self._stats.append((t, stats))

    def _run(self) -> None:
        while not self._stop.wait(self.flush_interval):
            self.flush()

    def flush(self) -> int:
        """Send what is buffered now; returns the number of rows sent. Thread-safe."""
        with self._lock:
            if not self._open:
                return 0
            buf, sbuf = self._rows, self._stats
            rows = [buf.popleft() for _ in range(len(buf))]
            stats = [sbuf.popleft() for _ in range(len(sbuf))]
            width = self.width
            rows = [r for r in rows if len(r) == width]
            if not rows and not stats:
                return 0
            start = time.perf_counter()
            try:
                self._send(rows, stats)
            except Exception as exc:  # telemetry must never take the station down
                self._errors += 1
                if self._errors == 1:
                    self.problems.append(f"telemetry ({self.side}) failed to send: {exc}")
                if self._errors <= 3:
                    self._warn(f"teleop: rerun telemetry ({self.side}) failed to send: {exc!r}")
                return 0
            spent = time.perf_counter() - start
            self.flushes += 1
            self.flush_s_total += spent
            self.flush_s_max = max(self.flush_s_max, spent)
            self.rows_sent += len(rows)
            return len(rows)

    def _send(self, rows: list[tuple[float, ...]], stats: list[tuple[float, Mapping[str, Any]]]) -> None:
        raise NotImplementedError

    def _finish(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        """Flush everything, stop the thread, finish the recording (file footer). Idempotent."""
        self.append = _discard
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=10.0)
        if self._open:
            self.flush()
        with self._lock:
            self._open = False
            self._finish()  # idempotent: also reaps a worker that died

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RerunSink(_BufferedSink):
    """Streams one station's rows to rerun from a background thread of this process.

    The tick thread calls :meth:`append` with the station's row tuple (a deque append) and,
    at any rate, :meth:`append_stats`; every ``flush_interval`` a background thread sends
    the buffered rows as record batches (the scalar series every tick, the scene at
    ``draw_hz``) into its own ``rr.RecordingStream``. :meth:`close` flushes everything and
    stops the thread (idempotent). For a real-time daemon prefer :class:`ProcessSink`
    (the same, in a worker process): rerun's encoding holds this process's GIL ~0.5-1 ms a
    flush, which a waking tick thread then waits for (see ``tools/bench_telemetry.py``).

    Args:
        side: ``"local"`` or ``"remote"``; the entity tree root.
        session: session name; the recording id is derived from it (same in both processes).
        schema: the station's row schema (``LOCAL_SCHEMA`` / ``REMOTE_SCHEMA``); ``t`` first.
        viewer: where the data goes (:func:`parse_viewer`); ``save`` without a path writes
            ``out_dir/<side>.rrd``.
        arm: the station's arm (link lengths for the drawing).
        wall_x: the wall's x in the remote base frame (m), or None.
        flush_interval: seconds between sends (20-50 ms keeps the viewer live).
        draw_hz: scene frames per second of station time.
        origin: the base position in the scene (m); default local (0, 0), remote (2.6, 0).
        out_dir: directory for ``save`` without a path and for the no-display fallback.
        bounds: the scene's visible (x, y) ranges for the blueprint (:func:`scene_bounds`).
        blueprint: the layout to send (default :func:`default_blueprint` with ``bounds``);
            both stations must send the same one.
        max_buffer: rows kept when the flusher falls behind (older ones are dropped).
        series: the row columns plotted (default :data:`LIVE_SERIES`; None: every column).
        group: scalar series per record batch; the flusher yields the GIL (``time.sleep(0)``)
            between batches (0 = one batch).
        background: start the flusher thread (False: the caller calls :meth:`flush` or
            :meth:`send_block`, as the worker of :class:`ProcessSink` does).
        warn: where messages go (default stderr).
    """

    def __init__(
        self,
        side: str,
        session: str,
        schema: Schema,
        *,
        viewer: ViewerSpec,
        arm: ArmParams,
        wall_x: float | None,
        flush_interval: float = 0.03,
        draw_hz: float = 30.0,
        origin: tuple[float, float] | None = None,
        out_dir: str | os.PathLike[str] | None = None,
        bounds: tuple[tuple[float, float], tuple[float, float]] | None = None,
        blueprint: rrb.Blueprint | None = None,
        max_buffer: int = 60_000,
        series: Collection[str] | None = LIVE_SERIES,
        group: int = 4,
        background: bool = True,
        warn: Callable[[str], None] | None = None,
    ) -> None:
        super().__init__(side, session, schema, flush_interval=flush_interval, max_buffer=max_buffer, warn=warn)
        self._encoder = SideEncoder(side, schema, arm=arm, wall_x=wall_x, origin=origin, draw_hz=draw_hz, series=series)
        self.group = group
        self.viewer = viewer.resolve(side=side, out_dir=out_dir, warn=self._warn)
        self.rec: rr.RecordingStream | None = None
        if self.viewer.kind == "none":
            return
        disable_analytics()
        r = _rr()
        rec = r.RecordingStream(APPLICATION_ID, recording_id=self.recording_id, send_properties=True)
        self.viewer = _attach(rec, self.viewer, blueprint or default_blueprint(bounds=bounds), side, self._warn)
        if self.viewer.kind == "none":
            return
        rec.send_recording_name(session)
        self._encoder.log_static(rec)
        self.rec = rec
        self._start(background)

    @classmethod
    def for_scenario(
        cls,
        side: str,
        session: str,
        scenario: Scenario,
        *,
        schema: Schema,
        viewer: ViewerSpec,
        out_dir: str | os.PathLike[str] | None = None,
        **kwargs: Any,
    ) -> RerunSink:
        """The sink of one station of a scenario (``schema``: the station's row schema)."""
        return cls(side, session, viewer=viewer, out_dir=out_dir, **_scenario_kwargs(side, scenario, schema), **kwargs)

    @property
    def path(self) -> Path | None:
        """The ``.rrd`` file written (``save``), else None."""
        return self.viewer.path if self.viewer.kind == "save" else None

    def _send(self, rows: list[tuple[float, ...]], stats: list[tuple[float, Mapping[str, Any]]]) -> None:
        self.send_block(np.asarray(rows, dtype=np.float64) if rows else None, stats)

    def send_block(self, block: np.ndarray | None, stats: Sequence[tuple[float, Mapping[str, Any]]] = ()) -> None:
        """Encode and send rows ``block`` (N, row width) and stats samples now (flusher side)."""
        rec = self.rec
        if rec is None:
            return
        pause = time.sleep
        send = _rr().send_record_batch
        enc = self._encoder
        if block is not None and len(block):
            for b in enc.scalar_batches(block, group=self.group):
                pause(0)  # hand the GIL to a waking tick thread between native calls
                send(b, recording=rec)
            pause(0)
            scene = enc.scene_batch(_block_arrays(enc.schema, block))
            if scene is not None:
                pause(0)
                send(scene, recording=rec)
        sb = enc.stats_batch(stats)
        if sb is not None:
            pause(0)
            send(sb, recording=rec)

    def _finish(self) -> None:
        rec, self.rec = self.rec, None
        if rec is not None:
            rec.flush(timeout_sec=10.0)
            rec.disconnect()


def _scenario_kwargs(side: str, scenario: Scenario, schema: Schema) -> dict[str, Any]:
    _check_side(side)
    params = scenario.local if side == "local" else scenario.remote
    return {
        "schema": schema,
        "arm": params.arm,
        "wall_x": scenario.wall.x if scenario.wall is not None and side == "remote" else None,
        "origin": scene_origin(side, scenario.local.arm, scenario.remote.arm),
        "bounds": scene_bounds(scenario.local.arm, scenario.remote.arm),
    }


_ARM_FIELDS = ("m1", "m2", "I1", "I2", "l1", "l2", "lc1", "lc2", "gravity")
_FRAME = struct.Struct("<cI")  # kind, payload length


class ProcessSink(_BufferedSink):
    """:class:`RerunSink` in a worker process, so rerun never runs in the station's process.

    The worker (``python -m teleop.shared.runtime.telemetry --worker``) runs a :class:`RerunSink` without
    its own thread and sends each block of rows as it arrives on its stdin; it ignores SIGINT
    and finishes the recording when its stdin closes (:meth:`close`, or this process dying).

    The tick's side is the same as :class:`RerunSink` (``append`` is the deque's append,
    ~20 ns); the flusher thread only packs the rows (``struct``, ~7 us for 30 rows) and
    writes them to the worker's stdin (the write releases the GIL). The worker runs under
    SCHED_IDLE, so waking it never preempts the tick. Measured on this 2-vCPU VM at 1 kHz
    (``tools/bench_telemetry.py``): tick lateness p99 ~180 us against ~120 us without
    telemetry and ~720 us with :class:`RerunSink` in the station's process.

    ``inline=True``: no thread at all; ``append`` queues the row and, once
    ``flush_interval`` of station time (the row's ``t``) has passed, packs the queued rows
    and writes them without blocking (a stalled worker fills a backlog of at most
    ``max_backlog`` bytes, beyond which rows are dropped and counted in ``dropped_rows``).
    Lateness is about the same, but one tick per flush interval pays ~70-100 us, so it is
    not the default. Other arguments as :class:`RerunSink`, plus ``python`` (the
    interpreter of the worker).
    """

    def __init__(
        self,
        side: str,
        session: str,
        schema: Schema,
        *,
        viewer: ViewerSpec,
        arm: ArmParams,
        wall_x: float | None,
        flush_interval: float = 0.03,
        draw_hz: float = 30.0,
        origin: tuple[float, float] | None = None,
        out_dir: str | os.PathLike[str] | None = None,
        bounds: tuple[tuple[float, float], tuple[float, float]] | None = None,
        max_buffer: int = 60_000,
        series: Collection[str] | None = LIVE_SERIES,
        inline: bool = False,
        max_backlog: int = 16 << 20,
        python: str | None = None,
        warn: Callable[[str], None] | None = None,
        segment_mb: float = DEFAULT_SEGMENT_MB,
        worker_mb: float = DEFAULT_WORKER_MB,
        max_disk_mb: float = DEFAULT_MAX_DISK_MB,
    ) -> None:
        super().__init__(side, session, schema, flush_interval=flush_interval, max_buffer=max_buffer, warn=warn)
        self.viewer = viewer.resolve(side=side, out_dir=out_dir, warn=self._warn)
        self.proc: subprocess.Popen[bytes] | None = None
        self._python = python
        self.segment_mb, self.worker_mb, self.max_disk_mb = segment_mb, worker_mb, max_disk_mb
        self.segments: list[Path] = []  # the save files written, oldest first (kept ones)
        self.dropped_segments = 0
        self.rotations = 0
        self.worker_rss_max_mb = 0.0
        self._next_check = time.perf_counter() + ROTATION_CHECK_S
        self._row_struct = struct.Struct("<" + "d" * self.width)
        self.inline = inline
        self.max_backlog = max_backlog
        self.dropped_rows = 0
        self._backlog = bytearray()
        self._t_pump = -math.inf
        if self.viewer.kind == "none":
            return
        if not (draw_hz > 0.0 and math.isfinite(draw_hz)):  # fail here, not in the worker
            raise ValueError(f"draw_hz must be finite and > 0, got {draw_hz}")
        disable_analytics()
        self._header = {
            "side": side,
            "session": session,
            "schema": [[name, width] for name, width in schema],
            "viewer": str(self.viewer),
            "arm": {k: getattr(arm, k) for k in _ARM_FIELDS},
            "wall_x": wall_x,
            "origin": list(origin) if origin is not None else None,
            "bounds": [list(bounds[0]), list(bounds[1])] if bounds is not None else None,
            "draw_hz": draw_hz,
            "series": sorted(series) if series is not None else None,
        }
        try:
            self._spawn(self.viewer)
        except OSError as exc:
            self._warn(f"teleop: could not start the {side} telemetry worker ({exc}); telemetry is off")
            self._finish()
            return
        if inline:
            os.set_blocking(self._fd, False)
            self._open = True
            self.append = self._append_inline
        else:
            self._start()

    def _spawn(self, viewer: ViewerSpec) -> None:
        """Start a worker writing to ``viewer`` (the header names it); raises ``OSError``."""
        self.proc = subprocess.Popen(  # the installed package: no PYTHONPATH, no working directory assumed
            [self._python or sys.executable, "-m", "teleop.shared.runtime.telemetry", "--worker"],
            stdin=subprocess.PIPE,
        )
        assert self.proc.stdin is not None
        self._fd = self.proc.stdin.fileno()
        with contextlib.suppress(OSError, AttributeError):  # a 1 MiB pipe: ~6 s of rows at 1 kHz
            import fcntl

            fcntl.fcntl(self._fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), 1 << 20)
        self._write(json.dumps(self._header | {"viewer": str(viewer)}).encode() + b"\n")
        if viewer.kind == "save" and viewer.path is not None:
            self.segments.append(viewer.path)

    def _maybe_rotate(self) -> None:
        """Flusher thread, every few seconds: a worker over ``worker_mb`` of memory, or a save
        file over ``segment_mb``, is closed and a fresh worker continues in a new segment
        (``<side>.001.rrd``, ...); beyond ``max_disk_mb`` the oldest segments are deleted.

        Rerun's SDK grows with what it has written (~30 MB/min here, see docs/BENCHMARKS.md):
        a new process is the only reliable bound. Not in inline mode (the tick writes there).
        """
        now = time.perf_counter()
        if self.inline or now < self._next_check or self.proc is None:
            return
        self._next_check = now + ROTATION_CHECK_S
        import psutil

        try:
            rss = psutil.Process(self.proc.pid).memory_info().rss / 2**20
        except psutil.Error:
            return
        self.worker_rss_max_mb = max(self.worker_rss_max_mb, rss)
        size = _file_mb(self.segments[-1]) if self.segments else 0.0
        if rss < self.worker_mb and size < self.segment_mb:
            return
        if self.segments and size == 0.0:  # the worker has written nothing yet: let it start first
            return
        viewer = self.viewer
        if viewer.kind == "save" and viewer.path is not None:
            base = self.segments[0]
            viewer = ViewerSpec("save", path=base.with_name(f"{base.stem}.{self.rotations + 1:03d}.rrd"))
        self._finish()
        try:
            self._spawn(viewer)
        except OSError as exc:
            self._warn(f"teleop: could not restart the {self.side} telemetry worker ({exc}); telemetry is off")
            self._open = False
            self.append = _discard
            return
        self.rotations += 1
        while len(self.segments) > 1 and sum(_file_mb(p) for p in self.segments) > self.max_disk_mb:
            oldest = self.segments.pop(0)
            with contextlib.suppress(OSError):
                oldest.unlink()
            self.dropped_segments += 1

    def stats(self) -> dict[str, Any]:
        """What the sink did (JSON-ready): rows, files, rotations, the worker's peak memory."""
        return {
            "rows_sent": self.rows_sent,
            "dropped_rows": self.dropped_rows,
            "segments": [str(p) for p in self.segments],
            "rotations": self.rotations,
            "dropped_segments": self.dropped_segments,
            "worker_rss_max_mb": self.worker_rss_max_mb,
            "budget_mb": {"segment": self.segment_mb, "worker": self.worker_mb, "disk": self.max_disk_mb},
        }

    def _append_inline(self, row: tuple[float, ...]) -> None:
        """The tick's ``append`` in inline mode: queue, and every flush interval, pack and write."""
        self._rows.append(row)
        try:
            t = row[0]
        except IndexError:  # an empty row (a station before its first step): dropped by flush
            return
        if t - self._t_pump >= self.flush_interval or t < self._t_pump:
            self._t_pump = t
            self.flush()

    @classmethod
    def for_scenario(
        cls,
        side: str,
        session: str,
        scenario: Scenario,
        *,
        schema: Schema,
        viewer: ViewerSpec,
        out_dir: str | os.PathLike[str] | None = None,
        **kwargs: Any,
    ) -> ProcessSink:
        """The sink of one station of a scenario (``schema``: the station's row schema)."""
        return cls(side, session, viewer=viewer, out_dir=out_dir, **_scenario_kwargs(side, scenario, schema), **kwargs)

    @property
    def path(self) -> Path | None:
        """The ``.rrd`` file the worker writes (``save``), else None."""
        return self.viewer.path if self.viewer.kind == "save" else None

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view) :]

    def _send(self, rows: list[tuple[float, ...]], stats: list[tuple[float, Mapping[str, Any]]]) -> None:
        parts = []
        if rows:
            pack = self._row_struct.pack  # 7 us for 30 rows (array('d', chain(...)) takes 22)
            payload = b"".join([pack(*r) for r in rows])
            parts += [_FRAME.pack(b"R", len(payload)), payload]
        if stats:
            payload = json.dumps([[t, _flatten(d)] for t, d in stats]).encode()
            parts += [_FRAME.pack(b"S", len(payload)), payload]
        try:
            if self.inline:
                self._push(b"".join(parts), len(rows))
            else:
                self._write(b"".join(parts))
                self._maybe_rotate()
        except OSError as exc:  # the worker died: stop feeding it
            self._open = False
            self.append = _discard
            code = self.proc.poll() if self.proc is not None else None
            raise RuntimeError(f"the telemetry worker is gone (exit code {code}): {exc}") from exc

    def _push(self, data: bytes, n_rows: int) -> None:
        """Non-blocking: queue ``data`` behind the backlog (or drop it when the backlog is full)
        and write as much of the backlog as the pipe takes now."""
        backlog = self._backlog
        if len(backlog) + len(data) > self.max_backlog:
            self.dropped_rows += n_rows
            self.rows_sent -= n_rows
        else:
            backlog += data
        if backlog:
            try:
                written = os.write(self._fd, backlog)
            except BlockingIOError:
                return
            del backlog[:written]

    def _finish(self) -> None:
        proc, self.proc = self.proc, None
        if proc is None:
            return
        if self._backlog:  # the rows the pipe did not take yet: now blocking
            with contextlib.suppress(OSError):
                os.set_blocking(self._fd, True)
                self._write(bytes(self._backlog))
            self._backlog.clear()
        with contextlib.suppress(OSError):
            assert proc.stdin is not None
            proc.stdin.close()
        try:
            code = proc.wait(timeout=60.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
        if code != 0:
            self._warn(f"teleop: the {self.side} telemetry worker exited with code {code}")
            self.problems.append(f"the {self.side} telemetry worker exited with code {code} (see its lines above)")


def _file_mb(path: Path) -> float:
    try:
        return path.stat().st_size / 2**20
    except OSError:
        return 0.0


def _read_exact(stream: Any, n: int) -> bytes:
    out = bytearray()
    while len(out) < n:
        chunk = stream.read(n - len(out))
        if not chunk:
            raise EOFError
        out += chunk
    return bytes(out)


def _lower_priority() -> None:
    """Run the worker on spare CPU only: SCHED_IDLE on Linux (it never preempts the station's
    tick when the station's write wakes it; measured: without it a tick that writes waited
    ~0.1-0.5 ms for the CPU), else the lowest nice level."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))  # type: ignore[attr-defined]
        return
    except (AttributeError, OSError):
        pass
    with contextlib.suppress(AttributeError, OSError):
        os.nice(19)


def _worker_main() -> int:
    """The :class:`ProcessSink` worker: a header line, then frames on stdin, until EOF."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent closes us
    _lower_priority()
    stream = sys.stdin.buffer
    h = json.loads(stream.readline())
    schema: Schema = tuple((str(name), int(width)) for name, width in h["schema"])
    bounds = h["bounds"]
    sink = RerunSink(
        h["side"],
        h["session"],
        schema,
        viewer=parse_viewer(h["viewer"]),
        arm=ArmParams(**h["arm"]),
        wall_x=h["wall_x"],
        draw_hz=h["draw_hz"],
        origin=tuple(h["origin"]) if h["origin"] is not None else None,
        bounds=((bounds[0][0], bounds[0][1]), (bounds[1][0], bounds[1][1])) if bounds is not None else None,
        series=frozenset(h["series"]) if h["series"] is not None else None,
        background=False,
    )
    width = flat_width(schema)
    try:
        while True:
            try:
                kind, length = _FRAME.unpack(_read_exact(stream, _FRAME.size))
                payload = _read_exact(stream, length)
            except EOFError:
                break
            if not sink.enabled:
                continue  # keep draining so the station never blocks on a full pipe
            if kind == b"R":
                block = np.frombuffer(payload, dtype="<f8").reshape(-1, width)
                sink.send_block(block)
                sink.rows_sent += len(block)
            elif kind == b"S":
                sink.send_block(None, [(float(t), d) for t, d in json.loads(payload)])
    finally:
        sink.close()
    return 0


# --------------------------------------------------------------------------------------------
# recordings of traces, merging, reading back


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
        schemas: the (local, remote) stations' row schemas.
        viewer: also stream to a viewer (``spawn`` or ``connect``); ``save``/``none``/None: file only.
        draw_hz: scene frames per second.
        chunk_rows: rows per record batch.

    Returns:
        The path written.
    """
    local_schema, remote_schema = schemas
    disable_analytics()
    r = _rr()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    local, remote = split_trace(trace, schemas)
    blueprint = scenario_blueprint(scenario)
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
            _stderr(f"teleop: --viewer spawn needs a display (DISPLAY/WAYLAND_DISPLAY unset); wrote {out} only")
    elif viewer is not None and viewer.kind == "connect":
        sinks.append(r.GrpcSink(viewer.url))
    rec.set_sinks(*sinks, default_blueprint=blueprint)
    rec.send_recording_name(session)
    for side, view, schema in (("local", local, local_schema), ("remote", remote, remote_schema)):
        params = scenario.local if side == "local" else scenario.remote
        enc = SideEncoder(
            side,
            schema,
            arm=params.arm,
            wall_x=scenario.wall.x if scenario.wall is not None and side == "remote" else None,
            origin=scene_origin(side, scenario.local.arm, scenario.remote.arm),
            draw_hz=draw_hz,
        )
        enc.log_static(rec)
        block = _arrays_block(schema, view)
        for start in range(0, len(block), chunk_rows):
            for b in enc.batches(block[start : start + chunk_rows]):
                r.send_record_batch(b, recording=rec)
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


def make_sink(
    side: str, session: str, scenario: Scenario, settings: Any, *, schema: Schema, isolate: bool = True
) -> RerunSink | ProcessSink | None:
    """The daemon's sink: ``settings.viewer`` (a ``--viewer`` string) and ``settings.out`` (the
    run directory, "" for none) of a station's settings, for rows of ``schema`` (the
    station's, handed over by the daemon); None when telemetry is off.
    ``isolate`` (default): a :class:`ProcessSink`, rerun in a worker process; else in-process.

    Raises:
        ValueError: a bad ``--viewer`` value (naming the option).
    """
    spec = parse_viewer(str(getattr(settings, "viewer", "none") or "none"))
    if spec.kind == "none":
        return None
    out = getattr(settings, "out", "") or None
    cls: type[RerunSink] | type[ProcessSink] = ProcessSink if isolate else RerunSink
    budget = {"max_disk_mb": float(settings.max_disk_mb)} if isolate and hasattr(settings, "max_disk_mb") else {}
    sink = cls.for_scenario(side, session, scenario, schema=schema, viewer=spec, out_dir=out, **budget)
    return sink if sink.enabled else None


if __name__ == "__main__":
    if sys.argv[1:] == ["--worker"]:
        raise SystemExit(_worker_main())
    print(
        "usage: python -m teleop.shared.runtime.telemetry --worker  (the ProcessSink worker; reads stdin)",
        file=sys.stderr,
    )
    raise SystemExit(2)
