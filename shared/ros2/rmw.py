"""rmw_zenoh's names and framing, as plain functions (I/O-free, no threads): what a foreign Zenoh
program must say for ROS 2 nodes on rmw_zenoh (Jazzy and later) to see its topics.

From rmw_zenoh's ``docs/design.md`` and ``rmw_zenoh_cpp/src/detail/`` (``liveliness_utils.cpp``,
``attachment_helpers.cpp``, ``qos.cpp``), the 1.x line shipped with Jazzy:

* a topic's key expression: ``<domain>/<topic without its leading '/'>/<pkg>::msg::dds_::<Type>_/<RIHS01 hash>``;
* each sample's attachment (33 bytes): sequence number (int64 LE, from 1), source time (ns since the
  Unix epoch, int64 LE), the GID's length (one byte, 16) and the 16-byte publisher GID;
* liveliness tokens under the hermetic ``@ros2_lv`` prefix, one per node (``NN``) and per publisher
  (``MP``), with every ``/`` inside a name written as ``%``:
  ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]``;
* the QoS in a token: ``reliability:durability:history,depth:deadline:lifespan:liveliness`` (the last
  three ``sec,nsec`` pairs, liveliness ``kind,sec,nsec``), each part empty where it is rmw_zenoh's
  default (reliable, volatile, keep-last 42, infinite durations, automatic liveliness).
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass

ADMIN_SPACE = "@ros2_lv"
GID_SIZE = 16  # RMW_GID_STORAGE_SIZE
ATTACHMENT_SIZE = 8 + 8 + 1 + GID_SIZE
_ATTACHMENT = struct.Struct(f"<qqB{GID_SIZE}s")

# rmw/types.h enums
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
DOMAIN_MAX = 232  # ROS_DOMAIN_ID's range, 0-232 (docs.ros.org: "The ROS_DOMAIN_ID")


@dataclass(frozen=True)
class Qos:
    """A publisher's QoS as rmw_zenoh writes it in a liveliness token (rmw/types.h values)."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 42


DEFAULT_QOS = Qos()  # rmw_zenoh_cpp/src/detail/qos.cpp: its defaults, written as empty parts
SENSOR_DATA = Qos(reliability=BEST_EFFORT, depth=5)  # rmw_qos_profile_sensor_data: best effort, keep last 5


def qos_keyexpr(qos: Qos) -> str:
    """The QoS part of a token (empty where ``qos`` is rmw_zenoh's default; durations always infinite)."""

    def part(value: int, default: int) -> str:
        return "" if value == default else str(value)

    d = DEFAULT_QOS
    return (f"{part(qos.reliability, d.reliability)}:{part(qos.durability, d.durability)}:"
            f"{part(qos.history, d.history)},{part(qos.depth, d.depth)}:,:,:,,")  # fmt: skip


def mangle(name: str) -> str:
    """A name as one key chunk: every '/' written as '%' (``mangle_name``)."""
    return name.replace("/", "%")


def dds_type_name(typename: str) -> str:
    """``pkg/msg/Type`` as its DDS name ``pkg::msg::dds_::Type_`` (what the keys and tokens carry)."""
    pkg, kind, name = typename.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def topic_keyexpr(domain: int, topic: str, typename: str, type_hash: str) -> str:
    """A topic's data key: ``<domain>/<topic>/<dds type>/<hash>`` (``TopicInfo``'s ``topic_keyexpr_``)."""
    return f"{domain}/{topic.strip('/')}/{dds_type_name(typename)}/{type_hash}"


def node_token(domain: int, zid: str, node_id: int, namespace: str, node: str, enclave: str = "/") -> str:
    """The liveliness token of a node (``NN``; its entity id is its node id)."""
    return f"{ADMIN_SPACE}/{domain}/{zid}/{node_id}/{node_id}/NN/{mangle(enclave)}/{mangle(namespace)}/{node}"


def publisher_token(domain: int, zid: str, node_id: int, entity_id: int, namespace: str, node: str, topic: str,
                    typename: str, type_hash: str, qos: Qos, enclave: str = "/") -> str:  # fmt: skip
    """The liveliness token of a publisher (``MP``) of ``topic`` (fully qualified, with its leading '/')."""
    return (f"{ADMIN_SPACE}/{domain}/{zid}/{node_id}/{entity_id}/MP/{mangle(enclave)}/{mangle(namespace)}/{node}/"
            f"{mangle(topic)}/{dds_type_name(typename)}/{type_hash}/{qos_keyexpr(qos)}")  # fmt: skip


def subscription_token(domain: int, zid: str, node_id: int, entity_id: int, namespace: str, node: str, topic: str,
                       typename: str, type_hash: str, qos: Qos, enclave: str = "/") -> str:  # fmt: skip
    """The liveliness token of a subscription (``MS``): a publisher's with its kind (``ros2 topic info``)."""
    token = publisher_token(domain, zid, node_id, entity_id, namespace, node, topic, typename, type_hash, qos, enclave)
    head = f"{ADMIN_SPACE}/{domain}/{zid}/{node_id}/{entity_id}/"
    return f"{head}MS/{token[len(head) + 3 :]}"


def gid_for(token: str) -> bytes:
    """A publisher's 16-byte GID from its token. rmw_zenoh hashes the token with XXH3-128; this is
    BLAKE2b-128 (no new dependency): a subscriber only carries the GID along (message info), so any
    stable, unique 16 bytes do."""
    return hashlib.blake2b(token.encode(), digest_size=GID_SIZE).digest()


def attachment(sequence: int, source_time_ns: int, gid: bytes) -> bytes:
    """A sample's 33-byte attachment: sequence number, source time (ns, Unix epoch), 0x10, the GID."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID is {GID_SIZE} bytes, got {len(gid)}")
    return _ATTACHMENT.pack(sequence, source_time_ns, GID_SIZE, gid)


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence, source time ns, GID) of an attachment; ValueError unless it is 33 bytes with length 16."""
    if len(data) != ATTACHMENT_SIZE:
        raise ValueError(f"an rmw_zenoh attachment is {ATTACHMENT_SIZE} bytes, got {len(data)}")
    sequence, stamp, size, gid = _ATTACHMENT.unpack(data)
    if size != GID_SIZE:
        raise ValueError(f"GID length byte {size}, expected {GID_SIZE}")
    return sequence, stamp, gid


_NO_ATTACHMENT, _LONG_ATTACHMENT = 0, 255


def frame_sample(kind: int, payload: bytes, attachment: bytes | None) -> bytes:
    """A received sample as one bytes (what a subscription's ring carries to its receiver thread):
    ``kind`` (one byte, which topic), the attachment's length (one byte: 0 none, 255 longer than
    254, then left out), the attachment, the payload."""
    att = attachment or b""
    if len(att) >= _LONG_ATTACHMENT:
        return bytes((kind & 0xFF, _LONG_ATTACHMENT)) + payload
    return bytes((kind & 0xFF, len(att))) + att + payload


def unframe_sample(data: bytes) -> tuple[int, bytes | None, bytes]:
    """(kind, attachment or None, payload) of :func:`frame_sample`'s bytes; ValueError if shorter than its head."""
    if len(data) < 2 or len(data) < 2 + (data[1] if data[1] != _LONG_ATTACHMENT else 0):
        raise ValueError(f"a framed sample of {len(data)} bytes is shorter than its head")
    kind, size = data[0], data[1]
    if size == _LONG_ATTACHMENT:
        return kind, None, data[2:]
    return kind, (data[2 : 2 + size] if size else None), data[2 + size :]
