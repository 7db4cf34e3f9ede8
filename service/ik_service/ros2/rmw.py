"""What rmw_zenoh puts on the wire besides the payload: keys, liveliness tokens, attachments.

Pure (no zenoh import): strings and bytes in, strings and bytes out.

- Data key (topics and services): ``<domain>/<name without outer slashes>/<dds type>/<RIHS01>``,
  e.g. ``0/ik_service/compute_ik/moveit_msgs::srv::dds_::GetPositionIK_/RIHS01_054e...``.
- Liveliness tokens: a node ``@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<ns>/<node>``, an
  entity ``@ros2_lv/<domain>/<zid>/<nid>/<eid>/<kind>/<enclave>/<ns>/<node>/<name>/<type>/<hash>/
  <qos>`` (13 components); names mangled (``/`` -> ``%``, empty -> ``%``); kinds ``NN``, ``MP``
  (publisher), ``MS`` (subscription), ``SS`` (service server), ``SC`` (client). The QoS chunk has
  six ``:``-separated groups: reliability, durability, ``history,depth``, ``deadline s,ns``,
  ``lifespan s,ns``, ``liveliness kind,s,ns``; an empty field is the rmw default.
- Attachment: ``int64 seq`` LE, ``int64 source timestamp [ns]`` LE, then the 16-byte GID as a
  zenoh-ext sequence (LEB128 length ``0x10`` + 16 bytes): 33 bytes. Jazzy releases before 0.2.4
  wrote each value after a label string (``"sequence_number"``, ``"source_timestamp"``,
  ``"source_gid"``, each LEB128-length prefixed): 77 bytes. :func:`decode_attachment` takes both
  and says which it was, so a reply goes back in the form received.
"""

from __future__ import annotations

import re
import struct
import time
from enum import Enum
from typing import NamedTuple

LIVELINESS_ROOT = "@ros2_lv"
"""First chunk of every rmw_zenoh liveliness token (hermetic: ``*`` never matches it)."""

SERVICE_QOS = "::,10:,:,:,,"
"""QoS chunk of a service (keep last 10, the rest default), as rmw_zenoh's design document shows."""

TOPIC_QOS = "1:2:1,10:,:,:,,"
"""QoS chunk of our publishers and subscriptions: reliable, volatile, keep last 10 (ROS's
``SystemDefaultsQoS`` as ros2_control's controllers subscribe with)."""

ENTITY_KINDS = ("MP", "MS", "SS", "SC")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_DIGITS = re.compile(r"^\d*$")


def strip_slashes(name: str) -> str:
    """``/a/b/`` -> ``a/b`` (rmw_zenoh strips outer slashes of a name in a data key)."""
    return name.strip("/")


def mangle(name: str) -> str:
    """A name as one key chunk: each ``/`` becomes ``%``; an empty name is ``%``."""
    return name.replace("/", "%") if name else "%"


def unmangle(chunk: str) -> str:
    """Inverse of :func:`mangle` (``%`` alone is the empty name)."""
    return "" if chunk == "%" else chunk.replace("%", "/")


def data_key(domain: int, name: str, dds_type: str, type_hash: str) -> str:
    """The key a topic is published on, or a service's queryable is declared on."""
    return f"{domain}/{strip_slashes(name)}/{dds_type}/{type_hash}"


def check_name(name: str, what: str) -> str:
    """A ROS name made of ``/``-separated identifiers (ValueError naming what is valid)."""
    parts = [p for p in name.split("/") if p]
    if not parts or not all(_NAME.match(p) for p in parts) or "//" in name:
        raise ValueError(
            f"{what} {name!r} is not a ROS name: '/'-separated parts of letters, digits and '_', "
            "each starting with a letter or '_'"
        )
    return name


def resolve(name: str, namespace: str, node: str) -> str:
    """A fully qualified name: absolute stays, ``~/x`` is ``<ns>/<node>/x``, else ``<ns>/x``."""
    ns = "/" + strip_slashes(namespace)
    if name.startswith("/"):
        out = name
    elif name.startswith("~"):
        out = f"{ns.rstrip('/')}/{node}/{name[1:].lstrip('/')}"
    else:
        out = f"{ns.rstrip('/')}/{name}"
    return check_name(out.rstrip("/"), "name")


def node_token(
    domain: int, zid: str, node_id: int, namespace: str, node: str, enclave: str = ""
) -> str:
    """The NN token of a node (``namespace`` like ``/`` or ``/arm``)."""
    ns = "" if strip_slashes(namespace) == "" else "/" + strip_slashes(namespace)
    return (
        f"{LIVELINESS_ROOT}/{domain}/{zid}/{node_id}/{node_id}/NN/{mangle(enclave)}/"
        f"{mangle(ns)}/{node}"
    )


def entity_token(
    domain: int,
    zid: str,
    node_id: int,
    entity_id: int,
    kind: str,
    namespace: str,
    node: str,
    name: str,
    dds_type: str,
    type_hash: str,
    qos: str,
    enclave: str = "",
) -> str:
    """An MP/MS/SS/SC token (13 components); ``name`` is fully qualified (``/ik_service/x``)."""
    if kind not in ENTITY_KINDS:
        raise ValueError(f"entity kind {kind!r}; valid: {list(ENTITY_KINDS)}")
    base = node_token(domain, zid, node_id, namespace, node, enclave).replace(
        f"/{node_id}/{node_id}/NN/", f"/{node_id}/{entity_id}/{kind}/", 1
    )
    return f"{base}/{mangle(name)}/{dds_type}/{type_hash}/{qos}"


class QoS(NamedTuple):
    """A parsed QoS chunk (None: the rmw default)."""

    reliability: int | None
    durability: int | None
    history: int | None
    depth: int | None
    deadline: tuple[int | None, int | None]
    lifespan: tuple[int | None, int | None]
    liveliness: tuple[int | None, int | None, int | None]


def parse_qos(text: str) -> QoS:
    """Parse a QoS chunk as rmw_zenoh's ``keyexpr_to_qos`` does (ValueError when it cannot)."""
    groups = text.split(":")
    if len(groups) != 6:
        raise ValueError(f"QoS {text!r}: {len(groups)} ':'-separated groups, expected 6")
    shape = (1, 1, 2, 2, 2, 3)
    fields: list[tuple[int | None, ...]] = []
    for g, n in zip(groups, shape, strict=True):
        parts = g.split(",")
        if len(parts) != n or not all(_DIGITS.match(p) for p in parts):
            raise ValueError(f"QoS {text!r}: group {g!r} needs {n} ','-separated numbers")
        fields.append(tuple(int(p) if p else None for p in parts))
    return QoS(
        fields[0][0],
        fields[1][0],
        fields[2][0],
        fields[2][1],
        (fields[3][0], fields[3][1]),
        (fields[4][0], fields[4][1]),
        (fields[5][0], fields[5][1], fields[5][2]),
    )


class Entity(NamedTuple):
    """A parsed liveliness token (node tokens leave the last four fields None)."""

    domain: int
    zid: str
    node_id: str
    entity_id: str
    kind: str
    enclave: str
    namespace: str
    node: str
    name: str | None = None
    dds_type: str | None = None
    type_hash: str | None = None
    qos: QoS | None = None


def parse_token(key: str) -> Entity:
    """Parse a token as rmw_zenoh's ``Entity::make`` does.

    Raises:
        ValueError: not under ``@ros2_lv``, an empty component, an unknown kind, a non-node
            token without exactly 13 components, or a QoS chunk that does not parse.
    """
    parts = key.split("/")
    if parts[0] != LIVELINESS_ROOT:
        raise ValueError(f"{key!r} is not under {LIVELINESS_ROOT}")
    parts = parts[1:]
    if len(parts) < 8 or not all(parts):
        raise ValueError(f"{key!r}: needs at least 8 non-empty components after the root")
    domain, zid, nid, eid, kind, enclave, ns, node = parts[:8]
    if not domain.isdigit():
        raise ValueError(f"{key!r}: domain {domain!r} is not a number")
    head = (int(domain), zid, nid, eid, kind, unmangle(enclave), unmangle(ns) or "/", node)
    if kind == "NN":
        if len(parts) != 8:
            raise ValueError(f"{key!r}: a node token has 8 components, got {len(parts)}")
        return Entity(*head)
    if kind not in ENTITY_KINDS:
        raise ValueError(f"{key!r}: unknown entity kind {kind!r}")
    if len(parts) != 12:
        raise ValueError(f"{key!r}: an entity token has 13 components, got {len(parts) + 1}")
    name, dds_type, type_hash, qos = parts[8:]
    return Entity(*head, unmangle(name), dds_type, type_hash, parse_qos(qos))


def listing(tokens: list[str], kind: str = "SS") -> list[tuple[str, str]]:
    """``ros2 service list -t`` (``kind="SS"``) or ``topic list -t`` (``MP``) from tokens.

    Returns:
        Sorted unique ``(name, ros type)`` pairs, e.g. ``("/ik_service/compute_ik",
        "moveit_msgs/srv/GetPositionIK")``; tokens that do not parse are skipped.
    """
    out = set()
    for t in tokens:
        try:
            e = parse_token(t)
        except ValueError:
            continue
        if e.kind == kind and e.name is not None and e.dds_type is not None:
            out.add((e.name, ros_type_name(e.dds_type)))
    return sorted(out)


def ros_type_name(dds_type: str) -> str:
    """``pkg::srv::dds_::Name_`` -> ``pkg/srv/Name``."""
    pkg, kind, _, short = dds_type.split("::")
    return f"{pkg}/{kind}/{short.removesuffix('_')}"


# -- attachments ------------------------------------------------------------------------------

ATTACHMENT_SIZE = 33
_PLAIN = struct.Struct("<qqB16s")
_LABELS = (b"sequence_number", b"source_timestamp", b"source_gid")


class AttachmentForm(Enum):
    """Which attachment layout a message carried."""

    PLAIN = "plain"  # rmw_zenoh >= 0.2.4 (Jazzy), 0.6 (Rolling): 33 bytes
    LABELLED = "labelled"  # Jazzy before 0.2.4: each value after its label string


class Attachment(NamedTuple):
    """A decoded attachment."""

    seq: int
    timestamp_ns: int
    gid: bytes
    form: AttachmentForm = AttachmentForm.PLAIN


def encode_attachment(
    seq: int,
    gid: bytes,
    timestamp_ns: int | None = None,
    form: AttachmentForm = AttachmentForm.PLAIN,
) -> bytes:
    """The attachment bytes (``timestamp_ns`` default: now)."""
    if len(gid) != 16:
        raise ValueError(f"a GID has 16 bytes, got {len(gid)}")
    ts = time.time_ns() if timestamp_ns is None else timestamp_ns
    if form is AttachmentForm.PLAIN:
        return _PLAIN.pack(seq, ts, 16, gid)
    a, b, c = (bytes([len(label)]) + label for label in _LABELS)
    return a + struct.pack("<q", seq) + b + struct.pack("<q", ts) + c + b"\x10" + gid


def decode_attachment(data: bytes | None) -> Attachment:
    """Decode either form (by shape); ValueError for anything else (missing, short, foreign).

    The plain form may carry trailing bytes (rmw_zenoh reads the first 33 and ignores the rest).
    """
    if not data:
        raise ValueError("no attachment (rmw_zenoh sends sequence number, timestamp and GID)")
    if data[0] == len(_LABELS[0]) and data[1 : 1 + len(_LABELS[0])] == _LABELS[0]:
        expected = encode_attachment(0, bytes(16), 0, AttachmentForm.LABELLED)
        if len(data) < len(expected):
            raise ValueError(f"labelled attachment of {len(data)} bytes, expected {len(expected)}")
        i = 16
        seq = struct.unpack_from("<q", data, i)[0]
        i += 8
        if data[i : i + 17] != bytes([16]) + _LABELS[1]:
            raise ValueError("labelled attachment without 'source_timestamp'")
        ts = struct.unpack_from("<q", data, i + 17)[0]
        i += 25
        if data[i : i + 12] != bytes([10]) + _LABELS[2] + b"\x10":
            raise ValueError("labelled attachment without a 16-byte 'source_gid'")
        return Attachment(seq, ts, bytes(data[i + 12 : i + 28]), AttachmentForm.LABELLED)
    if len(data) < ATTACHMENT_SIZE:
        raise ValueError(f"attachment of {len(data)} bytes, expected {ATTACHMENT_SIZE}")
    seq, ts, n, gid = _PLAIN.unpack_from(data)
    if n != 16:
        raise ValueError(f"attachment GID length {n}, expected 16")
    return Attachment(seq, ts, gid, AttachmentForm.PLAIN)


__all__ = [
    "ATTACHMENT_SIZE",
    "LIVELINESS_ROOT",
    "SERVICE_QOS",
    "TOPIC_QOS",
    "Attachment",
    "AttachmentForm",
    "Entity",
    "QoS",
    "check_name",
    "data_key",
    "decode_attachment",
    "encode_attachment",
    "entity_token",
    "listing",
    "mangle",
    "node_token",
    "parse_qos",
    "parse_token",
    "resolve",
    "ros_type_name",
    "strip_slashes",
    "unmangle",
]
