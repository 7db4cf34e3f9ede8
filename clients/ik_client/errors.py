"""Typed exceptions of the client: one per wire error code, plus transport outcomes.

The codes are the wire contract's (:mod:`ik_contract.codes`); the client does not import the
service. ``NO_IK_SOLUTION`` and ``TIMED_OUT`` are not raised by ``solve``: they are results
(``SolveResult.success`` is False and the best approximation is returned); call
``result.raise_for_status()`` to turn them into :class:`NoSolutionError` or
:class:`SolveTimedOutError`, both :class:`NotSolvedError`.

Nothing zenoh raises leaves the client as such: a configuration zenoh refuses is
:class:`ConfigError`, a session that cannot be opened :class:`ConnectError`, any other zenoh
failure :class:`TransportError`, each with a one-line message.

::

    IKClientError
    |-- ConfigError (also a ValueError)       bad endpoint, config file or --cfg value
    |-- TransportError                        no usable answer over zenoh
    |   |-- NoServiceError, ServiceTimeoutError, AccessDeniedError, ConnectError, ProtocolError
    `-- ServiceError                          the service answered with an error code
        |-- NotSolvedError                    NO_IK_SOLUTION, TIMED_OUT (a best approximation)
        |   |-- NoSolutionError, SolveTimedOutError
        `-- one class per request error code  ModelNotFoundError, InvalidTargetError, ...
"""

from __future__ import annotations

from typing import Any

from ik_contract.codes import Code

CODES: dict[str, int] = {c.name: int(c) for c in Code}
"""Wire error names -> codes (contract v1)."""


class IKClientError(Exception):
    """Base of every error the client raises."""


class ConfigError(IKClientError, ValueError):
    """The zenoh configuration is not usable: an endpoint, a config file or a ``--cfg`` value."""


class TransportError(IKClientError):
    """No usable answer came back over zenoh (or zenoh itself failed)."""


class NoServiceError(TransportError):
    """No service answers this key: no matching queryable and no service liveliness token."""


class ServiceTimeoutError(TransportError):
    """A service is there but did not answer in time (too slow, or overloaded)."""


class AccessDeniedError(TransportError):
    """The network's access control (the zenoh router's ACL) most likely refused this request.

    Raised when a query ended at once with zero replies although a service instance's liveliness
    token is visible and a queryable matching the key is declared: that is what zenoh does when an
    ACL denies the query (or the service's reply to it). zenoh itself sends no error, so the
    cause is inferred; see SECURITY.md for what can and cannot be told apart.

    Attributes:
        key: the key expression queried.
        services: zenoh ids of the service instances seen alive.
    """

    def __init__(self, message: str, key: str = "", services: tuple[str, ...] = ()) -> None:
        super().__init__(message)
        self.key = key
        self.services = services


class ConnectError(TransportError):
    """The zenoh session could not be opened: nothing to connect to, or the link was refused.

    With TLS and client certificates (or user/password), a router that refuses the credentials
    closes the link during the handshake; zenoh reports that like an unreachable endpoint, so the
    message says whether the endpoint accepted a TCP connection at all.
    """


class ProtocolError(TransportError):
    """The answer could not be decoded, or the service rejected the bytes (``reply_err``)."""


class ServiceError(IKClientError):
    """The service answered with an error code.

    Attributes:
        code: the wire ``error_code``.
        name: the wire ``error_name``.
        message: the service's explanation.
        reply: the whole decoded reply.
    """

    code = 99999

    def __init__(
        self, code: int, name: str, message: str, reply: dict[str, Any] | None = None
    ) -> None:
        super().__init__(f"{name} ({code}): {message}")
        self.code = code
        self.name = name
        self.message = message
        self.reply = reply or {}


class FailureError(ServiceError):
    """FAILURE: an unexpected service-side failure."""

    code = CODES["FAILURE"]


class NotSolvedError(ServiceError):
    """The search ended without a configuration within tolerance (a best approximation exists).

    ``NO_IK_SOLUTION`` when the search finished within its budget (every start allowed by
    ``max_restarts`` was tried), ``TIMED_OUT`` when the time budget ran out first.
    """


class SolveTimedOutError(NotSolvedError):
    """TIMED_OUT: the solve's time budget ran out before the search finished.

    Also the answer to work whose request deadline passed before it started (no solution then).
    """

    code = CODES["TIMED_OUT"]


class ModelNotFoundError(ServiceError):
    """INVALID_GROUP_NAME: no such model."""

    code = CODES["INVALID_GROUP_NAME"]


class InvalidTargetError(ServiceError):
    """INVALID_GOAL_CONSTRAINTS: the target pose is not finite or its quaternion is not unit."""

    code = CODES["INVALID_GOAL_CONSTRAINTS"]


class InvalidSeedError(ServiceError):
    """INVALID_ROBOT_STATE: seed or joints of the wrong size, not finite, or out of limits."""

    code = CODES["INVALID_ROBOT_STATE"]


class InvalidLinkError(ServiceError):
    """INVALID_LINK_NAME: no such tip frame."""

    code = CODES["INVALID_LINK_NAME"]


class NoSolutionError(NotSolvedError):
    """NO_IK_SOLUTION: the search finished (every start tried) without a solution in tolerance."""

    code = CODES["NO_IK_SOLUTION"]


class MalformedRequestError(ServiceError):
    """MALFORMED_REQUEST: the request does not match its schema."""

    code = CODES["MALFORMED_REQUEST"]


class UnsupportedVersionError(ServiceError):
    """UNSUPPORTED_VERSION: the service does not speak this protocol version."""

    code = CODES["UNSUPPORTED_VERSION"]


class BusyError(ServiceError):
    """BUSY: the service's queue is full; retry later."""

    code = CODES["BUSY"]


class TooLargeError(ServiceError):
    """TOO_LARGE: a request over a size or count limit."""

    code = CODES["TOO_LARGE"]


class UnknownSessionError(ServiceError):
    """UNKNOWN_SESSION: no such streaming session."""

    code = CODES["UNKNOWN_SESSION"]


class SessionLimitError(ServiceError):
    """SESSION_LIMIT: no more sessions on this instance."""

    code = CODES["SESSION_LIMIT"]


class InvalidOptionsError(ServiceError):
    """INVALID_OPTIONS: a solver option outside its range."""

    code = CODES["INVALID_OPTIONS"]


class InvalidModelError(ServiceError):
    """INVALID_MODEL: a URDF that cannot be used."""

    code = CODES["INVALID_MODEL"]


class ModelExistsError(ServiceError):
    """MODEL_EXISTS: the model id is taken."""

    code = CODES["MODEL_EXISTS"]


class InvalidJointError(ServiceError):
    """INVALID_JOINT_NAME: a joint name the model does not have."""

    code = CODES["INVALID_JOINT_NAME"]


class SessionTokenError(ServiceError):
    """INVALID_SESSION_TOKEN: a session request without the token of the session's open reply."""

    code = CODES["INVALID_SESSION_TOKEN"]


class ModelReadOnlyError(ServiceError):
    """MODEL_READ_ONLY: a preset model cannot be unregistered or replaced."""

    code = CODES["MODEL_READ_ONLY"]


_BY_CODE: dict[int, type[ServiceError]] = {
    cls.code: cls
    for cls in (
        FailureError,
        SolveTimedOutError,
        ModelNotFoundError,
        InvalidTargetError,
        InvalidSeedError,
        InvalidLinkError,
        NoSolutionError,
        MalformedRequestError,
        UnsupportedVersionError,
        BusyError,
        TooLargeError,
        UnknownSessionError,
        SessionLimitError,
        InvalidOptionsError,
        InvalidModelError,
        ModelExistsError,
        InvalidJointError,
        SessionTokenError,
        ModelReadOnlyError,
    )
}


def error_for(reply: dict[str, Any]) -> ServiceError:
    """The typed exception for an error reply (FailureError for an unknown code)."""
    code = int(reply.get("error_code", CODES["FAILURE"]))
    cls = _BY_CODE.get(code, ServiceError)
    return cls(code, str(reply.get("error_name", "UNKNOWN")), str(reply.get("message", "")), reply)


__all__ = [
    "CODES",
    "AccessDeniedError",
    "BusyError",
    "ConfigError",
    "ConnectError",
    "FailureError",
    "IKClientError",
    "InvalidJointError",
    "InvalidLinkError",
    "InvalidModelError",
    "InvalidOptionsError",
    "InvalidSeedError",
    "InvalidTargetError",
    "MalformedRequestError",
    "ModelExistsError",
    "ModelNotFoundError",
    "ModelReadOnlyError",
    "NoServiceError",
    "NoSolutionError",
    "NotSolvedError",
    "ProtocolError",
    "ServiceError",
    "ServiceTimeoutError",
    "SessionLimitError",
    "SessionTokenError",
    "SolveTimedOutError",
    "TooLargeError",
    "TransportError",
    "UnknownSessionError",
    "UnsupportedVersionError",
    "error_for",
]
