"""Safe parsing of URDF text supplied by users.

The text is size-limited, must not declare a DOCTYPE or entities (no external entities, no entity
expansion), must be a ``<robot>`` document, and is turned into a Pinocchio model from the string
itself: meshes are never needed or read.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import pinocchio as pin

from ik_service.errors import InvalidModel, TooLarge

MAX_URDF_BYTES = 2_000_000
"""Default size limit of an uploaded URDF, in bytes."""

_FORBIDDEN = re.compile(rb"<!\s*(DOCTYPE|ENTITY)", re.IGNORECASE)
_SUPPORTED_TYPES = ("revolute", "continuous", "prismatic", "fixed")


@dataclass(frozen=True)
class UrdfJoint:
    """A joint as declared in URDF text."""

    name: str
    type: str


def check_urdf_text(text: str, max_bytes: int = MAX_URDF_BYTES) -> list[UrdfJoint]:
    """Check URDF text and return its joints, without building a model.

    Args:
        text: the URDF document.
        max_bytes: size limit in bytes (UTF-8).

    Returns:
        The joints in document order with their URDF types.

    Raises:
        TooLarge: if the text is over ``max_bytes``.
        InvalidModel: if it declares a DOCTYPE or entities, is not well-formed XML, has no
            ``<robot>`` root, or has a joint without a name or type.

    """
    if not isinstance(text, str):
        raise InvalidModel(f"URDF must be text, got {type(text).__name__}")
    raw = text.encode("utf-8")
    if len(raw) > max_bytes:
        raise TooLarge("URDF text", len(raw), max_bytes)
    if _FORBIDDEN.search(raw):
        raise InvalidModel("URDF must not declare a DOCTYPE or entities")
    try:
        root = ET.fromstring(raw)
    except ET.ParseError as exc:
        raise InvalidModel(f"URDF is not well-formed XML: {exc}") from exc
    if root.tag != "robot":
        raise InvalidModel(f"URDF root element must be <robot>, got <{root.tag}>")
    if root.find("link") is None:
        raise InvalidModel("URDF declares no <link>")
    joints = []
    for element in root.iter("joint"):
        if element.find("parent") is None:  # transmission joints have no parent/child
            continue
        name, kind = element.get("name"), element.get("type")
        if not name or not kind:
            raise InvalidModel("every URDF <joint> needs a name and a type")
        joints.append(UrdfJoint(name, kind))
    return joints


def build_model(text: str, max_bytes: int = MAX_URDF_BYTES) -> tuple[pin.Model, list[UrdfJoint]]:
    """Build a fixed-base Pinocchio model from checked URDF text.

    Raises:
        TooLarge: see :func:`check_urdf_text`.
        InvalidModel: if the text fails the checks or Pinocchio cannot build a model from it.

    """
    joints = check_urdf_text(text, max_bytes)
    try:
        model = pin.buildModelFromXML(text)
    except Exception as exc:  # Pinocchio raises plain RuntimeError/ValueError from C++.
        raise InvalidModel(f"Pinocchio cannot build a model from this URDF: {exc}") from exc
    if model.njoints <= 1:
        raise InvalidModel("URDF has no movable joint")
    return model, joints


def supported_joint_types() -> tuple[str, ...]:
    """URDF joint types that may stay movable (others must be locked)."""
    return _SUPPORTED_TYPES
