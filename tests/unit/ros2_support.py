"""Test helpers for the ROS 2 adapter: the second codec (mcap-ros2-support) over the vendored
definitions, and field comparison between the two codecs' message objects."""

from __future__ import annotations

import re
from typing import Any

import numpy as np
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

from ik_service.ros2 import idl

SEPARATOR = "=" * 80


def _short(text: str) -> str:
    return re.sub(r"\b(\w+)/msg/(\w+)", r"\1/\2", text)


def mcap_schema(name: str) -> tuple[str, str]:
    """``(schema name, concatenated definition)`` of a vendored type, as MCAP files carry them."""
    top = idl.definition(name)
    parts = [_short(idl.canonical_text(top))]
    for d in idl.closure(name):
        if d.name.startswith("builtin_interfaces/"):
            continue  # mcap-ros2 knows Time and Duration
        parts.append(f"{SEPARATOR}\nMSG: {_short(d.name)}\n{_short(idl.canonical_text(d))}")
    return _short(name), "\n".join(parts)


def mcap_decode(name: str, data: bytes) -> Any:
    schema, text = mcap_schema(name)
    return generate_dynamic(schema, text)[schema](data)


def mcap_encode(name: str, msg: Any) -> bytes:
    schema, text = mcap_schema(name)
    return bytes(serialize_dynamic(schema, text)[schema](msg))


def plain(msg: Any) -> Any:
    """A message object of either codec as plain Python (dicts, lists, floats, strings)."""
    if isinstance(msg, str | bytes | int | float | bool) or msg is None:
        return msg
    if isinstance(msg, np.ndarray):
        return msg.tolist()
    if isinstance(msg, list | tuple):
        return [plain(m) for m in msg]
    if isinstance(msg, np.generic):
        return msg.item()
    slots = getattr(type(msg), "__slots__", None) or getattr(msg, "__dataclass_fields__", None)
    names = [n for n in (slots or vars(msg)) if not n.startswith("_")]
    return {n: plain(getattr(msg, n)) for n in names}
