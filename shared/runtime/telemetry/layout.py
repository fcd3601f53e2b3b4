"""What goes where in a recording: ids, entity paths, colours, the 2-D scene's geometry, the blueprint.

Pure and rerun-free except :func:`default_blueprint` (which imports ``rerun.blueprint`` when
called): the encoder, the sinks and ``tools/recording.py`` all read the layout from here, so a live
run and a recording of a trace look the same. The layout itself (one recording per session, the
entity paths and their units, the scene's placement of n-link arms): docs/TELEMETRY.md.
"""

from __future__ import annotations

import math
import re
import uuid
from collections.abc import Collection, Mapping, Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from teleop.shared.core.trace import Schema

if TYPE_CHECKING:
    import rerun.blueprint as rrb

APPLICATION_ID = "teleop"
TIMELINE = "station_time"
SIDES = ("local", "remote")
DEFAULT_REMOTE_ORIGIN = (2.6, 0.0)  # m; local reach + remote reach + 0.2 m for the paper's arms
FORCE_SCALE = 0.01  # m of arrow per N of contact force (30 N in contact -> 0.3 m, half a link)
_NAMESPACE = uuid.UUID("5b0f1c1e-7a35-4c1e-9d55-0e1e0b7e1e0a")  # fixed: session -> recording id


class _SideLike(Protocol):
    @property
    def arm(self) -> Any: ...  # a ChainModel: only :func:`link_lengths` reads it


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


Lengths = tuple[float, ...]
"""Link lengths of one arm, base to tip (m): n floats for n joints."""


def link_lengths(arm: Any) -> Lengths:
    """The link lengths of an arm (m, base to tip, n floats; a ``ChainModel`` or anything with its
    ``lengths``): the one place the drawing reads an arm. ValueError unless each is finite and > 0."""
    return check_lengths(tuple(float(v) for v in arm.lengths))


def side_lengths(scenario: Scenario, side: str) -> Lengths:
    """The link lengths of ``side``'s arm in a scenario (:func:`link_lengths`)."""
    check_side(side)
    return link_lengths((scenario.local if side == "local" else scenario.remote).arm)


def check_lengths(lengths: Sequence[float]) -> Lengths:
    """``lengths`` as a tuple; ValueError unless there is at least one and each is finite and > 0."""
    out = tuple(float(v) for v in lengths)
    if not out or not all(math.isfinite(v) and v > 0.0 for v in out):
        raise ValueError(f"link lengths must be one or more finite values > 0 m, got {list(lengths)}")
    return out


def reach(lengths: Sequence[float]) -> float:
    """How far the tip can be from the base (m): the sum of the link lengths."""
    return float(sum(lengths))


def chain_points(lengths: Sequence[float], q: np.ndarray, origin: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Scene points (N, n + 1, 2) of a planar chain: base, each joint after it, tip, for joint
    angles ``q`` (N, n) rad (relative: link k points along q_1 + ... + q_k from +x, y up).
    Scene units: ``(x, -y)`` of the base frame plus ``origin`` (rerun's 2-D view points y down)."""
    q = np.asarray(q, dtype=np.float64)
    links = np.asarray(lengths, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != len(links):
        raise ValueError(f"joint angles must be (N, {len(links)}) for {len(links)} links, got {q.shape}")
    angle = np.cumsum(q, axis=1)
    out = np.empty((len(q), len(links) + 1, 2))
    out[:, 0] = origin
    out[:, 1:, 0] = origin[0] + np.cumsum(links * np.cos(angle), axis=1)
    out[:, 1:, 1] = origin[1] - np.cumsum(links * np.sin(angle), axis=1)
    return out


JOINT_COLUMNS = ("q_l", "q_r")
"""Per-joint columns whose width is the number of joints of a station's schema."""


def joint_count(schema: Schema) -> int:
    """The number of joints of a station's rows: the width of its ``q_l`` / ``q_r`` column (ValueError if none)."""
    for name, width in schema:
        if name in JOINT_COLUMNS:
            return int(width)
    raise ValueError(f"schema has no joint-angle column ({' or '.join(JOINT_COLUMNS)}): {[n for n, _ in schema]}")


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
"""Row columns a live sink plots by default (each series is one ``send_columns`` call a flush,
~40-50 us in the worker); ``series=None`` plots every column (what a recording of a trace does)."""
PASSIVITY_SERIES = frozenset({"W_l", "W_r", "alpha_pc_l", "alpha_pc_r", "E_diss_l", "E_diss_r"})
"""What a live sink adds when the scenario's passivity layer is on: its observer W (J), its damping
alpha (N m s/rad) and the energy it dissipated (J), per channel."""


def live_series(scenario: Scenario) -> frozenset[str]:
    """The row columns a live sink of ``scenario`` plots: :data:`LIVE_SERIES`, with the passivity
    layer's when it is on."""
    passivity = getattr(scenario, "passivity", None)
    return LIVE_SERIES | PASSIVITY_SERIES if passivity is not None and passivity.enabled else LIVE_SERIES


VECTOR_COLUMNS = {"f_contact"}  # world-frame vectors: components x, y instead of joints


def recording_id_for(session: str) -> str:
    """The recording id (a UUID string) of a session name; the same in every process."""
    if not session:
        raise ValueError("session name must not be empty")
    return str(uuid.uuid5(_NAMESPACE, session))


def scene_origin(side: str, local_lengths: Sequence[float], remote_lengths: Sequence[float]) -> tuple[float, float]:
    """Where ``side``'s base sits in the shared 2-D scene (m): local at 0, remote to its right
    (``lengths``: each arm's link lengths, :func:`link_lengths`)."""
    check_side(side)
    if side == "local":
        return (0.0, 0.0)
    return (round(reach(local_lengths) + reach(remote_lengths) + 0.2, 6), 0.0)


def scene_bounds(
    local_lengths: Sequence[float],
    remote_lengths: Sequence[float],
    remote_origin: tuple[float, float] | None = None,
) -> tuple[tuple[float, float], tuple[float, float]]:
    """Visible x and y ranges of the scene (scene units: y down) holding both arms' workspaces."""
    ox = (remote_origin or scene_origin("remote", local_lengths, remote_lengths))[0]
    local_reach, remote_reach = reach(local_lengths), reach(remote_lengths)
    top = max(local_reach, remote_reach)
    return (-local_reach - 0.1, ox + remote_reach + 0.1), (-top - 0.15, 0.35)


def side_layout(side: str, scenario: Scenario) -> dict[str, Any]:
    """How ``side`` of a scenario is drawn: its link ``lengths``, ``wall_x`` (remote only, m in
    its base frame, or None), ``origin`` in the scene and the scene's ``bounds`` (keyword
    arguments of the sinks and of :class:`.encoder.SideEncoder`, ``bounds`` aside)."""
    local, remote = side_lengths(scenario, "local"), side_lengths(scenario, "remote")
    return {
        "lengths": local if side == "local" else remote,
        "wall_x": scenario.wall.x if scenario.wall is not None and side == "remote" else None,
        "origin": scene_origin(side, local, remote),
        "bounds": scene_bounds(local, remote),
    }


def check_side(side: str) -> None:
    """Raises ValueError unless ``side`` is ``"local"`` or ``"remote"``."""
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
            labels = ("x", "y") if name in VECTOR_COLUMNS and width == 2 else [f"j{j + 1}" for j in range(width)]
            for j in range(width):
                out.append((f"{base}/{labels[j]}", name, col + j, j))
        col += width
    return out


def series_color(side: str, name: str) -> tuple[int, int, int]:
    """The RGB colour of row column ``name`` of ``side``: its own, grey for set-points, else the side's."""
    if name in COLORS:
        return COLORS[name]
    if name.startswith("setpoint"):
        return COLORS["setpoint"]
    return COLORS[side]


_TIMING_RE = re.compile(r"late|miss|cost|jitter|overrun|tick|cpu")


def stats_key(key: str) -> str:
    """A top-level stats key under ``timing/`` (timing-like names) or ``link/`` (the rest); nested keys as they are."""
    if "/" in key:
        return key
    return ("timing/" if _TIMING_RE.search(key) else "link/") + key


def block_arrays(schema: Schema, block: np.ndarray) -> dict[str, np.ndarray]:
    """Column views of a row block (N, width): width-1 columns (N,), wider ones (N, width)."""
    out: dict[str, np.ndarray] = {}
    col = 0
    for name, w in schema:
        out[name] = block[:, col] if w == 1 else block[:, col : col + w]
        col += w
    return out


def flatten_stats(d: Mapping[str, Any], prefix: str = "") -> dict[str, float]:
    """Numeric leaves of a nested mapping, keys joined by '/' (each part escaped for rerun)."""
    out: dict[str, float] = {}
    for k, v in d.items():
        part = re.sub(r"[^A-Za-z0-9_./\-]", "_", str(k)).strip("/") or "_"
        key = f"{prefix}/{part}" if prefix else part
        if isinstance(v, Mapping):
            out.update(flatten_stats(v, key))
        elif isinstance(v, bool):
            out[key] = 1.0 if v else 0.0
        elif isinstance(v, int | float):
            out[key] = float(v)
    return out


def default_blueprint(
    *,
    bounds: tuple[tuple[float, float], tuple[float, float]] | None = None,
    joints: int = 2,
) -> rrb.Blueprint:
    """The viewer layout: on top the 2-D scene, delays and contact force, tabs of coupling mode, tick
    lateness and link counters; below, the paper's figures as a ``joints`` x 3 grid (joint angles,
    coordination errors, torques; both stations' series in each panel)."""
    import rerun.blueprint as rrb

    if joints < 1:
        raise ValueError(f"joints must be >= 1, got {joints}")
    if bounds is None:
        from teleop.shared.model.arm import LOCAL_ARM, REMOTE_ARM

        bounds = scene_bounds(link_lengths(LOCAL_ARM), link_lengths(REMOTE_ARM), DEFAULT_REMOTE_ORIGIN)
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
    grid = [
        ts(title.format(j=j), [p.format(j=j) for p in parts]) for j in range(1, joints + 1) for title, parts in figures
    ]
    top = rrb.Horizontal(
        scene,
        rrb.Vertical(
            ts("delays (s)", ["/local/delay", "/remote/delay"]),
            ts("contact force on the end effector (N)", ["/remote/f_contact/**"]),
        ),
        rrb.Tabs(
            ts("coupling mode / alpha", ["/local/mode", "/remote/mode", "/local/alpha", "/remote/alpha"]),
            ts(
                "passivity: W (J), damping, dissipated (J)",
                [
                    "/local/W_l/**",
                    "/remote/W_r/**",
                    "/local/alpha_pc_l/**",
                    "/remote/alpha_pc_r/**",
                    "/local/E_diss_l/**",
                    "/remote/E_diss_r/**",
                ],
            ),  # fmt: skip
            ts("tick lateness", ["/local/stats/timing/**", "/remote/stats/timing/**"]),
            ts(
                "link counters",
                ["+ /local/stats/**", "+ /remote/stats/**", "- /local/stats/timing/**", "- /remote/stats/timing/**"],
            ),
        ),
        column_shares=[3, 1.4, 1.2],
    )
    return rrb.Blueprint(
        rrb.Vertical(top, rrb.Grid(*grid, grid_columns=3), row_shares=[1, 0.75 * joints]),
        rrb.TimePanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
    )


def scenario_blueprint(scenario: Scenario, joints: int | None = None) -> rrb.Blueprint:
    """:func:`default_blueprint` with the scene bounds of a scenario's arms and ``joints`` rows
    of per-joint panels (default: as many as the local arm has links)."""
    local, remote = side_lengths(scenario, "local"), side_lengths(scenario, "remote")
    return default_blueprint(bounds=scene_bounds(local, remote), joints=joints or len(local))
