"""The one table that maps each :mod:`ik_service.errors` class to a wire error code.

The codes themselves (numbers, names, meanings) are the contract's: :mod:`ik_contract.codes`.
"""

from __future__ import annotations

from ik_contract.codes import Code

from ik_service import errors
from ik_service.solver.types import Status

ERROR_CODES: dict[type[errors.IKError], Code] = {
    errors.ModelNotFound: Code.INVALID_GROUP_NAME,
    errors.FrameNotFound: Code.INVALID_LINK_NAME,
    errors.JointNotFound: Code.INVALID_JOINT_NAME,
    errors.InvalidModel: Code.INVALID_MODEL,
    errors.ModelExists: Code.MODEL_EXISTS,
    errors.ModelReadOnly: Code.MODEL_READ_ONLY,
    errors.InvalidTarget: Code.INVALID_GOAL_CONSTRAINTS,
    errors.InvalidSeed: Code.INVALID_ROBOT_STATE,
    errors.InvalidOptions: Code.INVALID_OPTIONS,
    errors.MalformedRequest: Code.MALFORMED_REQUEST,
    errors.UnsupportedVersion: Code.UNSUPPORTED_VERSION,
    errors.Busy: Code.BUSY,
    errors.TooLarge: Code.TOO_LARGE,
    errors.UnknownSession: Code.UNKNOWN_SESSION,
    errors.SessionLimit: Code.SESSION_LIMIT,
    errors.SessionTokenMismatch: Code.INVALID_SESSION_TOKEN,
}
"""Exception class -> code; a subclass resolves to its nearest listed base (:func:`code_of`)."""

STATUS_CODES: dict[Status, Code] = {
    Status.SOLVED: Code.SUCCESS,
    Status.NO_SOLUTION: Code.NO_IK_SOLUTION,
    Status.TIMED_OUT: Code.TIMED_OUT,
}
"""Solve outcome -> code (a solve that ends without a solution is a normal reply)."""


def code_of(exc: BaseException) -> Code:
    """The wire code of an exception: its class's entry (or nearest base's), else FAILURE."""
    for cls in type(exc).__mro__:
        code = ERROR_CODES.get(cls)
        if code is not None:
            return code
    return Code.FAILURE


__all__ = ["ERROR_CODES", "STATUS_CODES", "Code", "code_of"]
