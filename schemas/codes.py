"""The error codes of the wire contract: numbers, names and meanings (the one table).

Codes reuse MoveIt's ``moveit_msgs/MoveItErrorCodes`` numbers where the meanings overlap; the rest
are in the project range (from -1001 down). Every reply carries ``error_code`` (the number) and
``error_name`` (the member name). ``schemas/README.md``'s table is :func:`markdown_table`'s output
(a unit test keeps them equal); the service maps its exceptions onto these codes, and the client
raises one exception class per code.
"""

from __future__ import annotations

import enum


class Code(enum.IntEnum):
    """Wire error codes (``error_code``; ``error_name`` is the member name)."""

    SUCCESS = 1
    FAILURE = 99999
    TIMED_OUT = -6
    INVALID_GROUP_NAME = -15
    INVALID_GOAL_CONSTRAINTS = -16
    INVALID_ROBOT_STATE = -17
    INVALID_LINK_NAME = -18
    NO_IK_SOLUTION = -31
    MALFORMED_REQUEST = -1001
    UNSUPPORTED_VERSION = -1002
    BUSY = -1003
    TOO_LARGE = -1004
    UNKNOWN_SESSION = -1005
    SESSION_LIMIT = -1006
    INVALID_OPTIONS = -1007
    INVALID_MODEL = -1008
    MODEL_EXISTS = -1009
    INVALID_JOINT_NAME = -1010
    INVALID_SESSION_TOKEN = -1011
    MODEL_READ_ONLY = -1012


MEANINGS: dict[Code, str] = {
    Code.SUCCESS: "done",
    Code.FAILURE: (
        "unexpected service failure (e.g. a worker process died or stopped responding); retry"
    ),
    Code.TIMED_OUT: (
        "the solve's time budget ran out (best approximation returned), or the request's "
        "deadline passed before it started (no solution)"
    ),
    Code.INVALID_GROUP_NAME: "unknown model id (the message lists the models)",
    Code.INVALID_GOAL_CONSTRAINTS: "target not finite, quaternion zero or not unit",
    Code.INVALID_ROBOT_STATE: (
        "seed / joints: wrong size, missing or duplicate joint, not finite, out of limits"
    ),
    Code.INVALID_LINK_NAME: "unknown tip frame (the message lists the frames)",
    Code.NO_IK_SOLUTION: "no configuration within tolerance (best approximation returned)",
    Code.MALFORMED_REQUEST: "not a map, schema violation (`path` says where), unknown endpoint",
    Code.UNSUPPORTED_VERSION: "`v` is not 1",
    Code.BUSY: (
        "the request queue is full (requests or targets waiting); retry later or on another "
        "instance"
    ),
    Code.TOO_LARGE: (
        "payload, batch, work (targets x `timeout_ms`), URDF (size, links, joints, degrees of "
        "freedom, tree depth) or model count over the service's limit"
    ),
    Code.UNKNOWN_SESSION: "no such streaming session",
    Code.SESSION_LIMIT: "no more sessions on this instance",
    Code.INVALID_OPTIONS: (
        "an option out of range (e.g. `timeout_ms` or `max_restarts` over the limit, "
        "`deadline_ms` below `timeout_ms`, both weights 0)"
    ),
    Code.INVALID_MODEL: (
        "URDF not usable (not XML, DOCTYPE/entities, not one tree, no movable joint, bad id, "
        "the builder crashed or ran out of its memory cap)"
    ),
    Code.MODEL_EXISTS: (
        "`register` under an id that is taken by other content (without `replace: true`), or by"
        " a preset"
    ),
    Code.INVALID_JOINT_NAME: "a joint name the model does not have",
    Code.INVALID_SESSION_TOKEN: (
        "a session update or close without the token of the session's open reply"
    ),
    Code.MODEL_READ_ONLY: (
        "`unregister` or `replace` of a preset (presets are chosen when the service starts)"
    ),
}
"""When each code is answered (the README's table)."""


def markdown_table() -> str:
    """The README's table of codes: ``| code | name | when |``, one row per code."""
    lines = ["| code | name | when |", "|---|---|---|"]
    lines += [f"| {int(c)} | {c.name} | {MEANINGS[c]} |" for c in Code]
    return "\n".join(lines)


__all__ = ["MEANINGS", "Code", "markdown_table"]
