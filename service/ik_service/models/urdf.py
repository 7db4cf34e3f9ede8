"""Safe parsing of URDF text supplied by users.

The text is size-limited, must not declare a DOCTYPE or entities (no external entities, no entity
expansion), must be a ``<robot>`` document, and is turned into a Pinocchio model from the string
itself: meshes are never needed or read.

Before Pinocchio sees the text, :func:`check_urdf_text` checks its structure against
:class:`UrdfLimits`: counts of links, joints and degrees of freedom (Pinocchio's data grows with
the cube of the degrees of freedom), the depth of the kinematic tree (Pinocchio's builder recurses
once per level), a single root and no cycle, and every number that enters the kinematics (origins
finite and within reach of their parent, axes finite and not zero, limits finite and ordered). A
URDF that passes cannot exhaust memory or the stack while it is built, and every failure names the
offending element.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass

import pinocchio as pin

from ik_service.errors import InvalidModel, TooLarge

MAX_URDF_BYTES = 2_000_000
"""Default size limit of an uploaded URDF, in bytes."""

_FORBIDDEN = re.compile(rb"<!\s*(DOCTYPE|ENTITY)", re.IGNORECASE)
_SUPPORTED_TYPES = ("revolute", "continuous", "prismatic", "fixed")
_DOF = {"revolute": 1, "continuous": 1, "prismatic": 1, "fixed": 0, "planar": 3, "floating": 6}
"""Degrees of freedom of each URDF joint type."""


@dataclass(frozen=True)
class UrdfLimits:
    """Bounds on a URDF's structure, checked before any model is built.

    Attributes:
        max_bytes: size of the text [bytes] (UTF-8).
        max_links: number of ``<link>`` elements.
        max_joints: number of ``<joint>`` elements (of the kinematic tree).
        max_dof: degrees of freedom left movable (after the locked joints).
        max_depth: links on the longest path from the root (the tree's depth).
        max_offset: largest coordinate of a joint origin [m] (relative to its parent link).
    """

    max_bytes: int = MAX_URDF_BYTES
    max_links: int = 1000
    max_joints: int = 1000
    max_dof: int = 64
    max_depth: int = 256
    max_offset: float = 1000.0


@dataclass(frozen=True)
class UrdfJoint:
    """A joint as declared in URDF text."""

    name: str
    type: str


def check_urdf_text(
    text: str, limits: UrdfLimits | int = UrdfLimits(), lock: Iterable[str] = ()
) -> list[UrdfJoint]:
    """Check URDF text and return its joints, without building a model.

    Args:
        text: the URDF document.
        limits: the structural bounds (an int is taken as ``max_bytes`` alone).
        lock: joints that will be locked (they do not count as degrees of freedom).

    Returns:
        The joints in document order with their URDF types.

    Raises:
        TooLarge: if the text, its links, joints, degrees of freedom or depth are over a limit.
        InvalidModel: if it declares a DOCTYPE or entities, is not well-formed XML, has no
            ``<robot>`` root, is not one tree of links, or has a joint without a name or type, or
            with an origin, axis or limit that is not a usable number.

    """
    if isinstance(limits, int):
        limits = UrdfLimits(max_bytes=limits)
    if not isinstance(text, str):
        raise InvalidModel(f"URDF must be text, got {type(text).__name__}")
    raw = text.encode("utf-8")
    if len(raw) > limits.max_bytes:
        raise TooLarge("URDF text", len(raw), limits.max_bytes)
    if _FORBIDDEN.search(raw):
        raise InvalidModel("URDF must not declare a DOCTYPE or entities")
    try:
        root = ET.fromstring(raw)
    except ET.ParseError as exc:
        raise InvalidModel(f"URDF is not well-formed XML: {exc}") from exc
    if root.tag != "robot":
        raise InvalidModel(f"URDF root element must be <robot>, got <{root.tag}>")
    links = [link.get("name") or "" for link in root.findall("link")]
    if not links:
        raise InvalidModel("URDF declares no <link>")
    if len(links) > limits.max_links:
        raise TooLarge("URDF link count", len(links), limits.max_links)
    if not all(links):
        raise InvalidModel("every URDF <link> needs a name")
    elements = [j for j in root.findall("joint") if j.find("parent") is not None]
    if len(elements) > limits.max_joints:
        raise TooLarge("URDF joint count", len(elements), limits.max_joints)
    joints = []
    parent_of: dict[str, str] = {}
    locked = set(lock)
    dof = 0
    link_set = set(links)
    for element in elements:  # transmission joints have no parent/child: skipped above
        name, kind = element.get("name"), element.get("type")
        if not name or not kind:
            raise InvalidModel("every URDF <joint> needs a name and a type")
        parent, child = _link_ref(element, "parent", name), _link_ref(element, "child", name)
        for link in (parent, child):
            if link not in link_set:
                raise InvalidModel(f"joint '{name}' refers to link '{link}', which is not declared")
        if child in parent_of:
            raise InvalidModel(f"link '{child}' is the child of two joints; a URDF is a tree")
        parent_of[child] = parent
        _check_numbers(element, name, kind, limits.max_offset)
        if name not in locked:
            dof += _DOF.get(kind, 0)
        joints.append(UrdfJoint(name, kind))
    if dof > limits.max_dof:
        raise TooLarge(
            "degrees of freedom (movable joints not locked)", dof, limits.max_dof
        ) from None
    _check_tree(links, parent_of, limits.max_depth)
    return joints


def _link_ref(element: ET.Element, tag: str, joint: str) -> str:
    link = element.find(tag)
    name = link.get("link") if link is not None else None
    if not name:
        raise InvalidModel(f"joint '{joint}' needs <{tag} link=...>")
    return name


def _floats(element: ET.Element | None, attr: str, default: str, what: str) -> list[float]:
    if element is None:
        return [float(v) for v in default.split()]
    text = element.get(attr, default)
    try:
        values = [float(v) for v in text.split()]
    except ValueError:
        raise InvalidModel(f"{what}: {attr}='{text[:60]}' is not a list of numbers") from None
    if len(values) != len(default.split()):
        raise InvalidModel(f"{what}: {attr} must have {len(default.split())} numbers, got {text!r}")
    if not all(math.isfinite(v) for v in values):
        raise InvalidModel(f"{what}: {attr}='{text[:60]}' must be finite")
    return values


def _check_numbers(element: ET.Element, name: str, kind: str, max_offset: float) -> None:
    """Origin, axis and limits of one joint: finite, bounded, not degenerate."""
    what = f"joint '{name}'"
    origin = element.find("origin")
    xyz = _floats(origin, "xyz", "0 0 0", f"{what} <origin>")
    _floats(origin, "rpy", "0 0 0", f"{what} <origin>")
    if max(abs(v) for v in xyz) > max_offset:
        raise InvalidModel(
            f"{what} <origin> xyz {xyz} is more than {max_offset:g} m from its parent link"
        )
    if _DOF.get(kind, 0) == 1:
        axis = _floats(element.find("axis"), "xyz", "1 0 0", f"{what} <axis>")
        if math.sqrt(sum(v * v for v in axis)) < 1e-6:
            raise InvalidModel(f"{what} <axis> xyz {axis} is zero; give a direction")
    limit = element.find("limit")
    if limit is not None:
        values = {}
        for attr in ("lower", "upper", "velocity", "effort"):
            if attr in limit.attrib:
                values[attr] = _floats(limit, attr, "0", f"{what} <limit>")[0]
        if values.get("lower", 0.0) > values.get("upper", 0.0) and kind != "continuous":
            raise InvalidModel(
                f"{what} <limit> lower {values['lower']:g} is above upper {values['upper']:g}"
            )
        if values.get("velocity", 0.0) < 0:
            raise InvalidModel(f"{what} <limit> velocity {values['velocity']:g} is negative")


def _check_tree(links: list[str], parent_of: dict[str, str], max_depth: int) -> None:
    """One root, no cycle, depth at most ``max_depth`` (iteratively: no recursion here)."""
    roots = [link for link in links if link not in parent_of]
    if len(roots) != 1:
        shown = roots[:5] if roots else "none (a cycle)"
        raise InvalidModel(f"URDF must have exactly one root link (one tree); roots: {shown}")
    depth: dict[str, int] = {roots[0]: 1}
    for link in links:
        path = []
        node = link
        while node not in depth:
            path.append(node)
            if len(path) > len(links):
                raise InvalidModel(f"URDF links form a cycle through '{link}'")
            node = parent_of[node]
        d = depth[node]
        for n in reversed(path):
            d += 1
            depth[n] = d
        if d > max_depth:
            raise TooLarge("URDF tree depth (links from the root)", d, max_depth)


def build_model(
    text: str, limits: UrdfLimits | int = UrdfLimits(), lock: Iterable[str] = ()
) -> tuple[pin.Model, list[UrdfJoint]]:
    """Build a fixed-base Pinocchio model from checked URDF text.

    Args:
        text: the URDF document.
        limits: see :func:`check_urdf_text`.
        lock: joints that will be locked (see :func:`check_urdf_text`).

    Raises:
        TooLarge: see :func:`check_urdf_text`.
        InvalidModel: if the text fails the checks or Pinocchio cannot build a model from it.

    """
    joints = check_urdf_text(text, limits, lock)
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
