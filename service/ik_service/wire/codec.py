"""msgpack codec and validation at the edge, for queries and session streams.

Queries: bytes -> checked request dict (:func:`decode`, :func:`check`), reply envelopes
(:func:`body`, :func:`error_body`) -> bytes (:func:`encode`). Streams: target and state messages
-> the session's typed inputs (:func:`target_command`, :func:`state_values`), and its typed
outputs -> ``ref`` and ``status`` messages (:func:`ref_message`, :func:`status_message`). The
message shapes are ``schemas/``'s; nothing else builds them.
"""

from __future__ import annotations

import hmac
import math
from collections.abc import Mapping
from typing import Any

import ik_contract
import msgpack
import numpy as np

from ik_service.diffik.records import Reference, StatusReport, TargetCommand, TipTarget
from ik_service.diffik.tasks import SessionTasks
from ik_service.errors import IKError, InvalidTarget, MalformedRequest, TooLarge, UnsupportedVersion
from ik_service.models.robot import RobotModel
from ik_service.solver.types import parse_pose
from ik_service.wire.codes import Code, code_of

VERSION = ik_contract.VERSION
ENCODING = "application/msgpack"


class Undecodable(Exception):
    """Bytes that are not msgpack (answered with ``reply_err``, the only case that is)."""


def decode(payload: bytes, max_bytes: int) -> Any:
    """Msgpack bytes -> Python object.

    Raises:
        TooLarge: if the payload is over ``max_bytes``.
        Undecodable: if it is not one complete msgpack object.
    """
    if len(payload) > max_bytes:
        raise TooLarge("request payload", len(payload), max_bytes)
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on bad input
        raise Undecodable(f"payload is not msgpack: {exc}") from None


MAX_REQUEST_ID = 128
"""Longest string ``request_id`` echoed [characters] (the schema's bound)."""


def request_id_of(message: Any) -> Any:
    """The request id to echo (None when absent, not a string or integer, or too long)."""
    if isinstance(message, dict):
        rid = message.get("request_id")
        if isinstance(rid, int) and not isinstance(rid, bool):
            return rid
        if isinstance(rid, str) and len(rid) <= MAX_REQUEST_ID:
            return rid
    return None


def check(message: Any, schema: str, defer: str | None = None) -> dict[str, Any]:
    """Check the version, then the message against its schema.

    Args:
        message: the decoded request.
        schema: schema name.
        defer: a list field whose items after the first are checked later (the batch ``targets``:
            the workers check their own chunk, in parallel); everything else is checked here.

    Raises:
        UnsupportedVersion: if ``v`` is present and not 1.
        MalformedRequest: if the message is not a map or does not match the schema.
    """
    if not isinstance(message, dict):
        raise MalformedRequest(f"request must be a msgpack map, got {type(message).__name__}")
    if "v" in message and message["v"] != VERSION:
        raise UnsupportedVersion(message["v"], [VERSION])
    checked = message
    if defer is not None:
        items = message.get(defer)
        if isinstance(items, list) and len(items) > 1:
            checked = dict(message)
            checked[defer] = items[:1]
    try:
        ik_contract.validator(schema)(checked)
    except ik_contract.JsonSchemaValueException as exc:
        path = ik_contract.error_path(exc)
        hint = ""
        definition = exc.definition if isinstance(exc.definition, dict) else {}
        if exc.rule in ("anyOf", "oneOf") and definition.get("description"):
            hint = f": {definition['description']}"
        raise MalformedRequest(f"{exc.message}{hint} (schema {schema})", path) from None
    return message


def body(
    request_id: Any, code: Code = Code.SUCCESS, message: str = "", **fields: Any
) -> dict[str, Any]:
    """A reply map with the envelope fields first."""
    out: dict[str, Any] = {
        "v": VERSION,
        "request_id": request_id,
        "error_code": int(code),
        "error_name": code.name,
        "message": message,
    }
    out.update(fields)
    return out


def error_body(request_id: Any, exc: BaseException) -> dict[str, Any]:
    """The reply map for an exception (code from the one table; FAILURE for the unexpected)."""
    code = code_of(exc)
    if isinstance(exc, IKError):
        extra: dict[str, Any] = {}
        if isinstance(exc, MalformedRequest) and exc.path:
            extra["path"] = exc.path
        return body(request_id, code, exc.message, **extra)
    return body(request_id, Code.FAILURE, f"internal error: {type(exc).__name__}: {exc}")


def result_item(outcome: BaseException | dict[str, Any]) -> dict[str, Any]:
    """One target's item of a batch reply for an error (an exception, or a reply map).

    The envelope's status fields without ``v`` and ``request_id`` (the batch reply has those).
    """
    item = error_body(None, outcome) if isinstance(outcome, BaseException) else dict(outcome)
    item.pop("v", None)
    item.pop("request_id", None)
    return item


def batch_reply(head: dict[str, Any], n: int, results: list[bytes]) -> bytes:
    """A batch reply: ``head``'s fields, then ``results`` (``n`` items, already encoded).

    The items come from the workers as encoded bytes; they are joined into the reply's
    ``results`` array without being decoded again.
    """
    packer = msgpack.Packer(use_bin_type=True)
    out = bytearray(packer.pack_map_header(len(head) + 1))
    for k, v in head.items():
        out += packer.pack(k)
        out += packer.pack(v)
    out += packer.pack("results")
    out += packer.pack_array_header(n)
    for part in results:
        out += part
    return bytes(out)


def encode(reply: dict[str, Any]) -> bytes:
    """Reply map -> msgpack bytes."""
    out: bytes = msgpack.packb(reply, use_bin_type=True)
    return out


# -- session streams ---------------------------------------------------------------------------


class Rejected(Exception):
    """A stream message refused; ``str(exc)`` says why (the session counts it)."""


def stream(payload: bytes, schema: str, token: str | None) -> dict[str, Any]:
    """Decode, authorise and validate one stream message (``target`` or ``state``).

    Args:
        payload: the sample's bytes.
        schema: ``target`` or ``state``.
        token: the session's ownership token the message must carry (None: not checked).

    Raises:
        Rejected: undecodable, without the right token, or not valid against its schema.
    """
    try:
        msg = msgpack.unpackb(payload, raw=False)
    except Exception as exc:  # msgpack raises several unrelated types on bad input
        raise Rejected(f"undecodable message: {exc}") from None
    if token is not None and not token_matches(msg, token):
        raise Rejected("message without the session's token (only its owner may send it)")
    try:
        ik_contract.validator(schema)(msg)
    except ik_contract.JsonSchemaValueException as exc:
        where = ".".join(str(p) for p in ik_contract.error_path(exc)) or "message"
        raise Rejected(f"{where}: {exc.message}") from None
    return dict(msg)


def token_matches(message: Any, token: str) -> bool:
    """True when ``message`` is a map whose ``token`` equals ``token`` (constant-time)."""
    given = message.get("token") if isinstance(message, Mapping) else None
    return isinstance(given, str) and hmac.compare_digest(given.encode(), token.encode())


def target_command(msg: Mapping[str, Any]) -> TargetCommand:
    """A schema-valid target message -> the session's input.

    Raises:
        InvalidTarget: a pose that is not finite or whose quaternion is not unit length, or a
            twist that is not 6 finite numbers.
    """
    pose = msg["pose"]
    position, orientation = pose["position"], pose["orientation"]
    R, p = parse_pose(position, orientation, "target pose")
    twist = None
    raw = msg.get("twist")
    if raw is not None:
        twist = np.asarray(raw, dtype=float).reshape(-1)
        if twist.shape != (6,) or not np.all(np.isfinite(twist)):
            raise InvalidTarget("twist must be 6 finite numbers [vx, vy, vz, wx, wy, wz]")
    others = tuple(
        TipTarget(t["tip"], *parse_pose(t["pose"]["position"], t["pose"]["orientation"],
                                        f"tips[{i}] pose"))
        for i, t in enumerate(msg.get("tips", ()))
    )  # fmt: skip
    return TargetCommand(int(msg["seq"]), R, p, twist, list(position), list(orientation), others)


def session_tasks(robot: RobotModel, req: Mapping[str, Any]) -> SessionTasks | None:
    """The further tips and posture of a session open request, or None when it has neither.

    Raises:
        InvalidSeed, JointNotFound: a bad posture. InvalidOptions: a bad weight or gain.
    """
    if "tips" not in req and "posture" not in req:
        return None
    tips = tuple((t["tip"], float(t.get("weight", 1.0))) for t in req.get("tips", ()))
    post = req.get("posture")
    if post is None:
        return SessionTasks(tips)
    joints = post["joints"]
    values = robot.values_from_named(list(joints["name"]), list(joints["position"]), "posture")
    return SessionTasks(
        tips,
        values,
        float(post.get("gain", SessionTasks.posture_gain)),
        float(post.get("weight", SessionTasks.posture_weight)),
    )


def state_values(robot: RobotModel, msg: Mapping[str, Any]) -> tuple[int, np.ndarray]:
    """A schema-valid state message -> ``(seq, joint values in model order)``.

    Raises:
        InvalidSeed, JointNotFound: see :meth:`RobotModel.values_from_named`.
    """
    joints = msg["joints"]
    values = robot.values_from_named(list(joints["name"]), list(joints["position"]), "state joints")
    return int(msg["seq"]), values


def ref_message(ref: Reference) -> dict[str, Any]:
    """The ``ref`` message of a tick's reference (``schemas/ref.json``)."""
    return {
        "session": ref.session,
        "seq": ref.tick,
        "stamp_ns": ref.stamp_ns,
        "name": ref.names,
        "position": ref.q,
        "velocity": ref.dq,
        "pos_err": ref.pos_err,
        "rot_err": ref.rot_err,
        "state": ref.state,
        "target_seq": ref.target_seq,
        "target_age_s": ref.target_age_s,
    }


def status_message(status: StatusReport) -> dict[str, Any]:
    """The ``status`` message of a session's report (``schemas/status.json``)."""
    return status._asdict()


def finite_or_none(values: Any) -> list[float | None]:
    """Limits for the wire: unbounded (infinite) values become None."""
    return [float(v) if math.isfinite(v) else None for v in values]


__all__ = [
    "ENCODING",
    "VERSION",
    "Rejected",
    "Undecodable",
    "batch_reply",
    "body",
    "check",
    "decode",
    "encode",
    "error_body",
    "finite_or_none",
    "ref_message",
    "request_id_of",
    "result_item",
    "state_values",
    "status_message",
    "stream",
    "target_command",
    "token_matches",
]
