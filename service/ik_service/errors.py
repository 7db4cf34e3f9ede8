"""The one exception hierarchy of the IK service.

Every error raised on purpose by the core (models, solver, differential IK) or by the wire edge is
an :class:`IKError`. Each carries structured fields naming what was wrong and what is valid; the
wire layer maps each class to an error code through a single table (``ik_service.wire.codes``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence


def _choices(values: Iterable[str], limit: int = 30) -> str:
    items = sorted(values)
    shown = ", ".join(items[:limit])
    if len(items) > limit:
        shown += f", ... ({len(items) - limit} more)"
    return f"[{shown}]"


class IKError(Exception):
    """Base class of every error the service raises on purpose."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message

    @classmethod
    def relayed(cls, message: str) -> IKError:
        """An error of this class carrying only its message (reported by another process)."""
        exc = cls.__new__(cls)
        IKError.__init__(exc, message)
        return exc


# --- core: models -------------------------------------------------------------------------------


class ModelNotFound(IKError):
    """A model id that the registry does not hold."""

    def __init__(self, model: str, available: Iterable[str]) -> None:
        self.model = model
        self.available = sorted(available)
        super().__init__(f"unknown model '{model}'; available models: {_choices(self.available)}")


class FrameNotFound(IKError):
    """A frame (tip) name that the model does not have."""

    def __init__(self, frame: str, available: Iterable[str], what: str = "frame") -> None:
        self.frame = frame
        self.available = sorted(available)
        super().__init__(f"unknown {what} '{frame}'; available: {_choices(self.available)}")


class JointNotFound(IKError):
    """A joint name that the model does not have."""

    def __init__(self, joint: str, available: Iterable[str]) -> None:
        self.joint = joint
        self.available = sorted(available)
        super().__init__(f"unknown joint '{joint}'; available joints: {_choices(self.available)}")


class InvalidModel(IKError):
    """A URDF (or model definition) that cannot be turned into a usable model."""


class ModelExists(IKError):
    """Registering a model under an id that is already taken.

    Args:
        model: the id.
        hint: what to do instead (default: choose another id).
    """

    def __init__(self, model: str, hint: str = "choose another id") -> None:
        self.model = model
        super().__init__(f"a model with id '{model}' is already registered; {hint}")


class ModelReadOnly(IKError):
    """Unregistering or replacing a model that cannot be changed (a preset of the instance)."""

    def __init__(self, model: str, action: str) -> None:
        self.model = model
        super().__init__(
            f"'{model}' is a preset of this service instance and cannot be {action}; presets "
            "are chosen when the service starts (ik-service --models); register your model "
            "under another id"
        )


class InvalidTarget(IKError):
    """A target pose that is not finite, or whose quaternion is zero or not unit length."""


class InvalidSeed(IKError):
    """A seed (or initial) joint configuration of the wrong size, not finite, or out of limits."""


class InvalidOptions(IKError):
    """Solver or session options outside their valid range."""


# --- wire edge ----------------------------------------------------------------------------------


class MalformedRequest(IKError):
    """A request that decodes but does not match its schema."""

    def __init__(self, message: str, path: Sequence[str | int] = ()) -> None:
        self.path = list(path)
        super().__init__(message)


class UnsupportedVersion(IKError):
    """A request whose ``v`` field names a protocol version the service does not speak."""

    def __init__(self, version: object, supported: Sequence[int] = (1,)) -> None:
        self.version = version
        self.supported = list(supported)
        super().__init__(f"unsupported protocol version {version!r}; supported: {self.supported}")


class Busy(IKError):
    """The request queue is full; try again later or on another instance."""


class TooLarge(IKError):
    """A request over a size or count limit.

    Args:
        what: what is too large (named in the message).
        size: its size.
        limit: the limit.
        hint: how to stay within the limit (appended to the message).
    """

    def __init__(self, what: str, size: float, limit: float, hint: str = "") -> None:
        self.what = what
        self.size = size
        self.limit = limit
        tail = f"; {hint}" if hint else ""
        super().__init__(f"{what} is too large: {size} > limit {limit}{tail}")


class UnknownSession(IKError):
    """A session id that the service does not hold (never opened, or already closed)."""

    def __init__(self, session: str, available: Iterable[str] = ()) -> None:
        self.session = session
        super().__init__(f"unknown session '{session}'; open sessions: {_choices(available)}")


class SessionTokenMismatch(IKError):
    """A session message or request without the token the session's open reply gave its owner."""

    def __init__(self, session: str) -> None:
        self.session = session
        super().__init__(
            f"session '{session}': missing or wrong token; only the client that opened the session "
            "(it holds the token of the open reply) may steer, update or close it"
        )


class SessionLimit(IKError):
    """No more sessions can be opened on this service instance."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        super().__init__(f"session limit reached ({limit} open sessions); close one or retry later")
