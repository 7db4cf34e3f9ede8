"""CDR payloads (XCDR1 with the 4-byte encapsulation header, little endian) through rosbags.

The codec is built from the vendored definitions (:mod:`ik_service.ros2.idl`, fully qualified
by :func:`~ik_service.ros2.idl.canonical_text`), never from a rosbags distro store, so the types
it encodes are exactly the ones whose hashes are advertised. rosbags names the parts of a
service ``pkg/srv/msg/Name_Request``; :meth:`Codec.encode` and friends take the ROS names
(``pkg/srv/Name_Request``) and translate.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from ik_service.ros2 import idl

_DTYPES = {
    "int8": np.int8,
    "uint8": np.uint8,
    "char": np.uint8,
    "byte": np.uint8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "int64": np.int64,
    "uint64": np.uint64,
    "float32": np.float32,
    "float64": np.float64,
    "bool": np.bool_,
}


def rosbags_name(name: str) -> str:
    """The rosbags name of a type: ``pkg/srv/X_Request`` -> ``pkg/srv/msg/X_Request``."""
    package, kind, short = name.split("/")
    return name if kind == "msg" else f"{package}/srv/msg/{short}"


class Codec:
    """Encoder and decoder of the vendored types ``names`` and everything they reference.

    Args:
        names: ROS type names (``pkg/msg/Name``, ``pkg/srv/Name_Request``, ...).
    """

    def __init__(self, names: list[str]) -> None:
        self.store = get_typestore(Stores.EMPTY)
        defs: dict[str, idl.MsgDef] = {}
        for n in names:
            defs[n] = idl.definition(n)
            defs.update((d.name, d) for d in idl.closure(n))
        types: dict[str, Any] = {}
        for name, d in defs.items():
            text = idl.canonical_text(d) or "uint8 structure_needs_at_least_one_member\n"
            types.update(get_types_from_msg(text, rosbags_name(name)))
        self.store.register(types)
        self.defs = defs

    def encode(self, name: str, msg: Any) -> bytes:
        """CDR bytes of a message object of type ``name``."""
        return bytes(self.store.serialize_cdr(msg, rosbags_name(name)))

    def decode(self, name: str, data: bytes) -> Any:
        """The message object in ``data`` (ValueError-like exceptions from rosbags on bad bytes)."""
        return self.store.deserialize_cdr(data, rosbags_name(name))

    def new(self, type_name: str, /, **fields: Any) -> Any:
        """A message of ``type_name``: ``fields`` as given, every other field at its zero value."""
        cls = self.store.types[rosbags_name(type_name)]
        defs = self.defs[type_name].fields
        values = {f.name: self._zero(f) for f in defs if f.name not in fields}
        return cls(**values, **fields)

    def _zero(self, f: idl.Field) -> Any:
        if f.array:
            n = f.size if f.array == "fixed" else 0
            if f.base in _DTYPES:
                return np.zeros(n, dtype=_DTYPES[f.base])
            if f.nested:
                return [self.new(f.base) for _ in range(n)]
            return [""] * n
        if f.nested:
            return self.new(f.base)
        if f.base in ("string", "wstring"):
            return ""
        if f.base in ("float32", "float64"):
            return 0.0
        return False if f.base == "bool" else 0


__all__ = ["Codec", "rosbags_name"]
