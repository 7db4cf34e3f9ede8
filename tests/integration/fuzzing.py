"""Hostile and careless messages for fuzzing the service over the wire (shared with bench/).

Three sources: random msgpack values built from the contract's own field names (so maps look like
requests), the schema examples with one field replaced or deleted, and fixed worst cases (huge
finite numbers, 100k-deep nesting, oversized payloads). :func:`check_reply` states what every
reply must be: exactly one, a msgpack map with the envelope, valid against its schema.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import ik_contract
import msgpack
from hypothesis import strategies as st

FIELDS = [
    "v", "request_id", "target", "targets", "position", "orientation", "seed", "name", "joints",
    "tip", "timeout_ms", "tolerance", "weights", "mode", "rng_seed", "max_iterations",
    "max_restarts", "urdf", "lock", "tips", "description", "session", "token", "params",
    "action", "seq", "pose", "twist", "initial", "rate_hz", "tau", "solver", "stamp_ns",
    "max_acceleration", "replace", "deadline_ms",
]  # fmt: skip
"""Field names of the contract: random maps use them, so they reach past the first checks."""

EXTREME_FLOATS = [
    0.0, -0.0, 1e308, -1e308, 1.7976931348623157e308, 5e-324, 1e-300, math.nan, math.inf,
    -math.inf, 1e16, 2.0**53 + 1, 1e6, -1e6,
]  # fmt: skip
EXTREME_INTS = [0, -1, 1, 2**63 - 1, -(2**63), 2**64 - 1, 2**31, 10**6, 10**9]

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.sampled_from(EXTREME_INTS),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(EXTREME_FLOATS),
    st.text(max_size=40),
    st.sampled_from(["panda", "panda_hand", "speed", "distance", "pause", "resume", "qp", ""]),
    st.binary(max_size=40),
)
keys = st.one_of(st.sampled_from(FIELDS), st.text(max_size=8))
values = st.recursive(
    scalars,
    lambda children: st.one_of(
        st.lists(children, max_size=8), st.dictionaries(keys, children, max_size=8)
    ),
    max_leaves=40,
)
"""Any msgpack-encodable value, biased toward the contract's shapes."""


def pack(value: Any) -> bytes:
    """Msgpack bytes of any value from :data:`values`."""
    return bytes(msgpack.packb(value, use_bin_type=True))


def example(name: str) -> Any:
    """A deep copy of one schema example (``<schema>.<example>``)."""
    return copy.deepcopy(ik_contract.examples()[name])


def paths(value: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every path (keys and indices) inside a nested value, the value's own first."""
    out = [prefix]
    if isinstance(value, dict):
        for k, v in value.items():
            out += paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out += paths(v, (*prefix, i))
    return out


@st.composite
def mutated(draw: Any, name: str) -> Any:
    """A schema example with one place replaced by a random value, or deleted."""
    msg = example(name)
    places = paths(msg)[1:]
    if not places:
        return draw(values)
    path = draw(st.sampled_from(places))
    parent = msg
    for k in path[:-1]:
        parent = parent[k]
    if draw(st.booleans()) and isinstance(parent, dict):
        del parent[path[-1]]
    else:
        parent[path[-1]] = draw(values)
    return msg


def deep(depth: int = 100_000) -> bytes:
    """A msgpack array nested ``depth`` deep (each level a one-element array)."""
    return b"\x91" * depth + b"\xc0"


def deep_map(depth: int = 100_000) -> bytes:
    """A msgpack map nested ``depth`` deep under the key ``target``."""
    return (b"\x81\xa6target" * depth) + b"\xc0"


REPLY_SCHEMAS = {
    "info": "info_reply",
    "fk": "fk_reply",
    "solve": "solve_reply",
    "register": "register_reply",
    "unregister": "unregister_reply",
    "session/open": "session_open_reply",
    "session/close": "session_close_reply",
    "session/update": "session_update_reply",
}


def check_reply(replies: list[Any], endpoint: str) -> dict[str, Any]:
    """Exactly one reply, a msgpack map with the envelope, valid against its schema.

    Returns:
        The decoded reply (a ``reply_err`` is returned with ``"_err": True``).
    """
    assert len(replies) == 1, f"{endpoint}: {len(replies)} replies"
    reply = replies[0]
    if reply.ok is None:  # only bytes that are not msgpack get reply_err, with the envelope
        body = msgpack.unpackb(reply.err.payload.to_bytes(), raw=False)
        ik_contract.validator("error_reply")(body)
        assert body["error_name"] == "MALFORMED_REQUEST", body
        return {**body, "_err": True}
    body = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
    assert isinstance(body, dict), body
    schema = REPLY_SCHEMAS.get(endpoint, "error_reply")
    if body.get("error_code") != 1 or schema not in ik_contract.names():
        schema = "error_reply"
    ik_contract.validator(schema)(body)
    assert isinstance(body["message"], str)
    return dict(body)


def finite_reference(ref: dict[str, Any]) -> bool:
    """True when a ref message's position and velocity are all finite numbers."""
    return all(
        isinstance(v, int | float) and math.isfinite(v) for v in ref["position"] + ref["velocity"]
    )
