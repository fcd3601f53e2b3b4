"""An operator from ROS 2 (``--operator ros2``): set-points as ``sensor_msgs/msg/JointState`` or
``geometry_msgs/msg/PoseStamped`` on rmw_zenoh's keys (sans-I/O; docs/ROS2.md, "An operator from ROS 2").

Topics, under the session's namespace ``/teleop/<session>``: ``operator/joint_setpoint`` (JointState:
``position`` the master's joints, rad; ``name`` empty, in joint order, or the station's names
``local_joint_1..n`` in any order; ``velocity`` and ``effort`` ignored) and ``operator/pose_setpoint``
(PoseStamped: ``pose.position`` x, y the end effector's target, m, through the gate's inverse kinematics;
``header.frame_id`` ``remote`` (or empty) or ``local``, whose arm's kinematics; z and the orientation
ignored: the arms are planar). The header stamp (ROS time: seconds since the Unix epoch, what
``ros2 topic pub`` writes for ``stamp: now``) is the set-point's ``t``.

ROS 2 messages carry no MAC: the daemon takes them only over mutual TLS to the ROS router (the
link, not the message, is authenticated). :class:`Ros2SetpointGate` decodes each framed sample
(:func:`teleop.shared.ros2.rmw.frame_sample`: topic, rmw_zenoh attachment, CDR payload) with rosbags'
CDR decoder and hands it to :class:`~teleop.shared.core.operator_input.SetpointGate`'s checks (t window,
order, rate, joint count and limits, inverse kinematics). A payload refused is counted by reason and
dropped: ``size``, ``attachment`` (none, or not rmw_zenoh's 33 bytes: rmw_zenoh drops such samples
too), ``cdr`` (does not decode as its type), ``t`` (a zero stamp), ``names``, ``q``, ``x``, ``frame``.
Threads: the operator receiver thread alone calls :meth:`Ros2SetpointGate.offer`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from teleop.shared.core.operator_input import (
    MAX_JOINTS,
    Q_LIMIT,
    OperatorInputParams,
    Setpoint,
    SetpointError,
    SetpointGate,
    _finite,
)
from teleop.shared.model.chain import ChainModel, JointVec
from teleop.shared.ros2 import rmw

JOINT_STATE = "sensor_msgs/msg/JointState"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
KIND_JOINTS, KIND_POSE = 0, 1
OPERATOR_TOPICS = ((KIND_JOINTS, "operator/joint_setpoint", JOINT_STATE), (KIND_POSE, "operator/pose_setpoint", POSE_STAMPED))  # fmt: skip
"""(kind, topic under the session's namespace, type) of each set-point topic."""
MAX_CDR_BYTES = 4096
"""The longest set-point message taken (bytes of CDR: a JointState of 32 named joints with rates is ~1.3 kB)."""
FRAMES = {"": "remote", "remote": "remote", "local": "local"}


def joint_names(n: int) -> tuple[str, ...]:
    """The master arm's joint names, as its ``local/joint_states`` topic publishes them."""
    return tuple(f"local_joint_{j + 1}" for j in range(n))


def _decode(payload: bytes, typename: str) -> Any:
    from teleop.shared.ros2.messages import typestore

    try:
        return typestore().deserialize_cdr(payload, typename)
    except Exception as exc:  # rosbags' SerdeError, numpy's ValueError, ...: never the receiver's end
        raise SetpointError("cdr", f"not a {typename}: {str(exc)[:120]}") from None


def _stamp(msg: Any) -> float:
    """The header stamp (s, ROS time); a zero stamp is refused (``t``: never stamped)."""
    sec, nsec = int(msg.header.stamp.sec), int(msg.header.stamp.nanosec)
    if sec == 0 and nsec == 0:
        raise SetpointError("t", "header.stamp is 0 (stamp each message: ros2 topic pub ... 'stamp: now')")
    if not 0 <= nsec < 1_000_000_000:
        raise SetpointError("t", f"header.stamp.nanosec {nsec} out of range")
    return sec + nsec * 1e-9


def decode_joint_state(payload: bytes, names: Sequence[str]) -> Setpoint:
    """The joint set-point (rad) of one JointState's CDR; ``names``: the arm's joint names, in joint order."""
    msg = _decode(payload, JOINT_STATE)
    t = _stamp(msg)
    position = [float(v) for v in msg.position]
    if not 1 <= len(position) <= MAX_JOINTS or not all(_finite(v) for v in position):
        raise SetpointError("q", f"position must hold 1 to {MAX_JOINTS} finite numbers, got {position[:8]}")
    given = list(msg.name)
    if given:
        if len(given) != len(position) or sorted(given) != sorted(names):
            raise SetpointError("names", f"name must be empty or the arm's joints {list(names)}, got {given[:8]}")
        by_name = dict(zip(given, position, strict=True))
        position = [by_name[n] for n in names]
    if any(abs(v) > Q_LIMIT for v in position):
        raise SetpointError("q", f"|q| must be <= 2 pi, got {position}")
    return Setpoint(t, tuple(position), None)


def decode_pose(payload: bytes) -> Setpoint:
    """The end-effector target (m) of one PoseStamped's CDR, in the frame its ``header.frame_id`` names."""
    msg = _decode(payload, POSE_STAMPED)
    t = _stamp(msg)
    frame = FRAMES.get(str(msg.header.frame_id))
    if frame is None:
        raise SetpointError("frame", f"header.frame_id must be remote, local or empty, got {msg.header.frame_id!r}")
    p = msg.pose.position
    x, y, z = float(p.x), float(p.y), float(p.z)
    if not (_finite(x) and _finite(y) and _finite(z)):
        raise SetpointError("x", f"pose.position must be finite, got {(x, y, z)}")
    return Setpoint(t, None, (x, y), frame)


class Ros2SetpointGate(SetpointGate):
    """:class:`SetpointGate` over framed ROS 2 samples (see the module doc): no MAC, the rest the same.
    ``arms`` and ``q0`` as for the gate; the master's joint names are ``local_joint_1..n``."""

    def __init__(self, params: OperatorInputParams, arms: Mapping[str, ChainModel], *,
                 q0: JointVec | None = None) -> None:  # fmt: skip
        self._setup(params, arms, q0)
        self.joint_names = joint_names(self.arms["local"].n if "local" in self.arms else 0)

    def decode(self, data: bytes) -> Setpoint:
        """The set-point of one framed sample; raises :class:`SetpointError`."""
        if len(data) > MAX_CDR_BYTES + 2 + rmw.ATTACHMENT_SIZE:
            raise SetpointError("size", f"{len(data)} bytes > {MAX_CDR_BYTES} of CDR")
        try:
            kind, attachment, payload = rmw.unframe_sample(data)
            if attachment is None:
                raise ValueError("no attachment")
            rmw.parse_attachment(attachment)
        except ValueError as exc:
            raise SetpointError("attachment", f"not rmw_zenoh's 33-byte attachment: {exc}") from None
        if kind == KIND_JOINTS:
            return decode_joint_state(payload, self.joint_names)
        if kind == KIND_POSE:
            return decode_pose(payload)
        raise SetpointError("cdr", f"no set-point topic of kind {kind}")
