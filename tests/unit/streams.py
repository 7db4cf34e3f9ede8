"""What the wire does with a session's streams, for tests of the pure session (no zenoh).

``offer_target`` and ``offer_state`` run a message through the same steps as a sample on the
session's ``target`` / ``state`` key (schema, parsing, then the session's own checks), rejecting
and counting exactly as the service would; ``wire_forms`` turns the session's typed outputs into
the ``ref`` and ``status`` messages the service publishes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import msgpack

from ik_service.errors import IKError
from ik_service.wire import codec


def offer_target(session: Any, msg: Any) -> bool:
    """A target message, as the service handles one arriving on ``.../target``."""
    try:
        cmd = codec.target_command(codec.stream(msgpack.packb(msg), "target", None))
    except (codec.Rejected, IKError) as exc:
        session.reject(str(exc))
        return False
    return bool(session.offer_target(cmd))


def offer_state(session: Any, msg: Any) -> bool:
    """A state message, as the service handles one arriving on ``.../state``."""
    try:
        seq, values = codec.state_values(
            session.robot, codec.stream(msgpack.packb(msg), "state", None)
        )
    except (codec.Rejected, IKError) as exc:
        session.reject(str(exc))
        return False
    return bool(session.offer_state(seq, values))


def wire_forms(refs: list[dict], statuses: list[dict]) -> dict[str, Callable[[Any], None]]:
    """``publish_ref`` / ``publish_status`` hooks that append the wire messages to the lists."""
    return {
        "publish_ref": lambda r: refs.append(codec.ref_message(r)),
        "publish_status": lambda st: statuses.append(codec.status_message(st)),
    }
