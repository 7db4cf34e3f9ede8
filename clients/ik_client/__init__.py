"""Python client of the IK service over zenoh + msgpack (the ``ik-client`` distribution).

::

    from ik_client import IKClient

    with IKClient() as ik:
        result = ik.solve("panda", [0.4, 0.1, 0.5], [1, 0, 0, 0])  # quaternion x y z w
"""

from ik_contract.zconfig import DEFAULT_ENDPOINT, ZenohOptions

from ik_client.client import IKClient
from ik_client.errors import (
    CODES,
    AccessDeniedError,
    BusyError,
    ConfigError,
    ConnectError,
    FailureError,
    IKClientError,
    InvalidJointError,
    InvalidLinkError,
    InvalidModelError,
    InvalidOptionsError,
    InvalidSeedError,
    InvalidTargetError,
    MalformedRequestError,
    ModelExistsError,
    ModelNotFoundError,
    ModelReadOnlyError,
    NoServiceError,
    NoSolutionError,
    NotSolvedError,
    ProtocolError,
    ServiceError,
    ServiceTimeoutError,
    SessionLimitError,
    SolveTimedOutError,
    TooLargeError,
    TransportError,
    UnknownSessionError,
    UnsupportedVersionError,
)
from ik_client.types import FKResult, JointSpec, ModelInfo, Pose, SolveResult, Unregistered

__version__ = "0.1.0"
"""Release of the ik-client distribution (the same as the ik-service release it ships with)."""

__all__ = [
    "CODES",
    "DEFAULT_ENDPOINT",
    "AccessDeniedError",
    "BusyError",
    "ConfigError",
    "ConnectError",
    "FKResult",
    "FailureError",
    "IKClient",
    "IKClientError",
    "InvalidJointError",
    "InvalidLinkError",
    "InvalidModelError",
    "InvalidOptionsError",
    "InvalidSeedError",
    "InvalidTargetError",
    "JointSpec",
    "MalformedRequestError",
    "ModelExistsError",
    "ModelInfo",
    "ModelNotFoundError",
    "ModelReadOnlyError",
    "NoServiceError",
    "NoSolutionError",
    "NotSolvedError",
    "Pose",
    "ProtocolError",
    "ServiceError",
    "ServiceTimeoutError",
    "SessionLimitError",
    "SolveResult",
    "SolveTimedOutError",
    "TooLargeError",
    "TransportError",
    "UnknownSessionError",
    "Unregistered",
    "UnsupportedVersionError",
    "ZenohOptions",
    "__version__",
]
