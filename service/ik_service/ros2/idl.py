"""ROS 2 interface definitions (``.msg`` / ``.srv`` text) and their RIHS01 type hashes.

Definitions are read from the copies vendored in ``interfaces/<pkg>/{msg,srv}/`` (sources and
licences in ``interfaces/NOTICE.md``). :func:`parse_msg` turns one ``.msg`` text into a
:class:`MsgDef` (fields with fully qualified nested names, constants dropped); a ``.srv`` gives
``<Name>_Request``, ``<Name>_Response`` and ``<Name>_Event`` the way ``rosidl_parser`` builds them.

The type hash follows ``rosidl_generator_type_description`` (``calculate_type_hash``): the type's
description and every type it references (sorted by name, each once) as
``{"type_description": ..., "referenced_type_descriptions": [...]}``, each field as
``{"name", "type": {"type_id", "capacity", "string_capacity", "nested_type_name"}}`` (default
values removed), serialised by ``json.dumps(separators=(", ", ": "))`` and hashed with SHA-256:
``RIHS01_<64 hex>``. As in ``rosidl_adapter`` (``.msg`` -> ``.idl``), ``char`` is ``uint8`` and
``byte`` is ``octet``; a struct without fields gets ``uint8 structure_needs_at_least_one_member``.
A service's own description has the three fields ``request_message``, ``response_message`` and
``event_message``.

Pure: no zenoh, no codec; :mod:`ik_service.ros2.cdr` builds its codec from :func:`canonical_text`.
"""

from __future__ import annotations

import functools
import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path

INTERFACES = Path(__file__).with_name("interfaces")
"""Root of the vendored definitions: ``<pkg>/msg/<Name>.msg``, ``<pkg>/srv/<Name>.srv``."""

# rosidl type_description_interfaces/msg/FieldType ids (after the .msg -> .idl mapping).
TYPE_IDS = {
    "nested": 1,
    "int8": 2,
    "uint8": 3,
    "int16": 4,
    "uint16": 5,
    "int32": 6,
    "uint32": 7,
    "int64": 8,
    "uint64": 9,
    "float32": 10,
    "float64": 11,
    "char": 3,
    "bool": 15,
    "byte": 16,
    "string": 17,
    "wstring": 18,
}
BOUNDED_STRING = {"string": 21, "wstring": 22}
ARRAY, BOUNDED_SEQUENCE, SEQUENCE = 48, 96, 144
"""Offsets added to a type id for ``T[N]``, ``T[<=N]`` and ``T[]``."""

PRIMITIVES = frozenset(TYPE_IDS) - {"nested"}

_FIELD = re.compile(
    r"^(?P<type>[A-Za-z][\w/]*(?:<=\d+)?)(?P<array>\[(?:<=)?\d*\])?\s+(?P<name>[a-z]\w*)"
    r"(?:\s+(?P<default>.+))?$"
)
_CONSTANT = re.compile(r"^\S+\s+[A-Z][A-Z0-9_]*\s*=")


@dataclass(frozen=True)
class Field:
    """One field of a message.

    Attributes:
        name: the field name.
        base: a primitive (``float64``, ``string``, ...) or a nested ``pkg/msg/Name``.
        string_bound: N of ``string<=N`` (0: unbounded).
        array: ``""`` (single value), ``"fixed"``, ``"bounded"`` or ``"sequence"``.
        size: N of ``T[N]`` / ``T[<=N]`` (0 for a sequence).
    """

    name: str
    base: str
    string_bound: int = 0
    array: str = ""
    size: int = 0

    @property
    def nested(self) -> bool:
        """Whether the base type is a message."""
        return self.base not in PRIMITIVES

    def type_text(self) -> str:
        """The field's type as ``.msg`` text, fully qualified (``pkg/msg/Name[]``)."""
        base = f"{self.base}<={self.string_bound}" if self.string_bound else self.base
        suffix = {
            "": "",
            "fixed": f"[{self.size}]",
            "bounded": f"[<={self.size}]",
            "sequence": "[]",
        }[self.array]
        return base + suffix

    def description(self) -> dict[str, object]:
        """The rosidl ``Field`` of the hashed description (no ``default_value``)."""
        if self.nested:
            tid = TYPE_IDS["nested"]
        elif self.string_bound:
            tid = BOUNDED_STRING[self.base]
        else:
            tid = TYPE_IDS[self.base]
        tid += {"": 0, "fixed": ARRAY, "bounded": BOUNDED_SEQUENCE, "sequence": SEQUENCE}[
            self.array
        ]
        return {
            "name": self.name,
            "type": {
                "type_id": tid,
                "capacity": self.size,
                "string_capacity": self.string_bound,
                "nested_type_name": self.base if self.nested else "",
            },
        }


@dataclass(frozen=True)
class MsgDef:
    """A message type: ``pkg/msg/Name`` (or ``pkg/srv/Name_Request`` ...) and its fields."""

    name: str
    fields: tuple[Field, ...]

    def description(self) -> dict[str, object]:
        """The rosidl ``IndividualTypeDescription`` (hashed form)."""
        fields = self.fields or (Field("structure_needs_at_least_one_member", "uint8"),)
        return {"type_name": self.name, "fields": [f.description() for f in fields]}


class DefinitionError(ValueError):
    """A definition text that cannot be parsed, or a type that is not vendored."""


def _qualify(base: str, package: str) -> str:
    if base in PRIMITIVES:
        return base
    if base == "Header":
        return "std_msgs/msg/Header"
    parts = base.split("/")
    if len(parts) == 1:
        return f"{package}/msg/{base}"
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    if len(parts) == 3:
        return base
    raise DefinitionError(f"bad type name {base!r}")


def _strip_comment(line: str) -> str:
    quote = ""
    for i, ch in enumerate(line):
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#":
            return line[:i].strip()
    return line.strip()


def parse_msg(text: str, name: str) -> MsgDef:
    """Parse one ``.msg`` text (constants are skipped: they are not part of the hash).

    Args:
        text: the definition.
        name: its full name, ``pkg/msg/Name`` (nested names without a package take ``pkg``).

    Raises:
        DefinitionError: on a line that is neither a field nor a constant.
    """
    package = name.split("/", 1)[0]
    fields = []
    for raw in text.splitlines():
        line = _strip_comment(raw)
        if not line or _CONSTANT.match(line):
            continue
        m = _FIELD.match(line)
        if m is None:
            raise DefinitionError(f"{name}: cannot parse {raw!r}")
        base, _, bound = m["type"].partition("<=")
        array, size = "", 0
        if m["array"]:
            inner = m["array"][1:-1]
            if inner.startswith("<="):
                array, size = "bounded", int(inner[2:])
            elif inner:
                array, size = "fixed", int(inner)
            else:
                array = "sequence"
        fields.append(Field(m["name"], _qualify(base, package), int(bound or 0), array, size))
    return MsgDef(name, tuple(fields))


def parse_srv(text: str, name: str) -> tuple[MsgDef, MsgDef, MsgDef]:
    """``(Request, Response, Event)`` of one ``.srv`` text; ``name`` is ``pkg/srv/Name``."""
    parts = re.split(r"^---\s*$", text, flags=re.M)
    if len(parts) != 2:
        raise DefinitionError(f"{name}: a .srv needs exactly one '---' line")
    request = parse_msg(parts[0], f"{name}_Request")  # relative names: <pkg>/msg/<Name>
    response = parse_msg(parts[1], f"{name}_Response")
    event = MsgDef(
        f"{name}_Event",
        (
            Field("info", "service_msgs/msg/ServiceEventInfo"),
            Field("request", request.name, array="bounded", size=1),
            Field("response", response.name, array="bounded", size=1),
        ),
    )
    return request, response, event


@functools.cache
def definition(name: str) -> MsgDef:
    """The vendored message ``pkg/msg/Name`` or service part ``pkg/srv/Name_{Request,...}``.

    Raises:
        DefinitionError: not vendored.
    """
    package, kind, short = _split(name)
    if kind == "srv":
        base, _, part = short.rpartition("_")
        request, response, event = parse_srv(_read(package, "srv", base), f"{package}/srv/{base}")
        return {"Request": request, "Response": response, "Event": event}[part]
    return parse_msg(_read(package, "msg", short), name)


def _split(name: str) -> tuple[str, str, str]:
    parts = name.split("/")
    if len(parts) != 3 or parts[1] not in ("msg", "srv"):
        raise DefinitionError(f"type name {name!r} is not pkg/msg/Name or pkg/srv/Name")
    return parts[0], parts[1], parts[2]


def _read(package: str, kind: str, short: str) -> str:
    path = INTERFACES / package / kind / f"{short}.{kind}"
    if not path.is_file():
        raise DefinitionError(f"{package}/{kind}/{short} is not vendored (looked in {path})")
    return path.read_text(encoding="utf-8")


def closure(name: str) -> list[MsgDef]:
    """Every message type ``name`` references, directly or not, sorted by name (``name`` not in)."""
    seen: dict[str, MsgDef] = {}
    todo = [f.base for f in _root(name).fields if f.nested]
    while todo:
        n = todo.pop()
        if n in seen:
            continue
        seen[n] = d = definition(n)
        todo.extend(f.base for f in d.fields if f.nested)
    return [seen[k] for k in sorted(seen)]


def _root(name: str) -> MsgDef:
    _, kind, short = _split(name)
    if kind == "srv" and not short.endswith(("_Request", "_Response", "_Event")):
        return MsgDef(
            name,
            (
                Field("request_message", f"{name}_Request"),
                Field("response_message", f"{name}_Response"),
                Field("event_message", f"{name}_Event"),
            ),
        )
    return definition(name)


@functools.cache
def type_hash(name: str) -> str:
    """The RIHS01 hash of a vendored message or service, e.g. ``RIHS01_df66...``."""
    data = {
        "type_description": _root(name).description(),
        "referenced_type_descriptions": [d.description() for d in closure(name)],
    }
    text = json.dumps(data, separators=(", ", ": "), sort_keys=False, allow_nan=False)
    return "RIHS01_" + hashlib.sha256(text.encode("utf-8")).hexdigest()


def canonical_text(d: MsgDef) -> str:
    """``d`` as ``.msg`` text with every nested type fully qualified (what the codecs read)."""
    return "".join(f"{f.type_text()} {f.name}\n" for f in d.fields)


def dds_type_name(name: str) -> str:
    """rmw_zenoh's type chunk: ``pkg/msg/Name`` -> ``pkg::msg::dds_::Name_``."""
    package, kind, short = _split(name)
    return f"{package}::{kind}::dds_::{short}_"


__all__ = [
    "INTERFACES",
    "DefinitionError",
    "Field",
    "MsgDef",
    "canonical_text",
    "closure",
    "dds_type_name",
    "definition",
    "parse_msg",
    "parse_srv",
    "type_hash",
]
