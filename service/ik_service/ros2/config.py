"""The ``[ros2]`` table of the service configuration (read only when the adapter is enabled).

```toml
[ros2]
domain_id = 0                 # default: $ROS_DOMAIN_ID, else 0
node_name = "ik_service"
namespace = "/"
joint_states = "/joint_states"      # where streaming sessions read measured joints

[ros2.services]               # "~/x" is <namespace>/<node_name>/x
compute_ik = "~/compute_ik"
compute_fk = "~/compute_fk"

[ros2.groups.panda_arm]       # MoveIt group name -> model (+ tip); a model id is a group too
model = "panda"
tip = "panda_hand_tcp"        # default: the model's default tip
base_frame = "panda_link0"    # the frame_id requests may use; default: the model's root link

[ros2.controllers.forward_position_controller]
kind = "forward"              # std_msgs/Float64MultiArray on <name>/commands
joints = ["panda_joint1", "panda_joint2"]   # the controller's order; default: the model's

[ros2.controllers.joint_trajectory_controller]
kind = "jtc"                  # one-point trajectory_msgs/JointTrajectory on <name>/joint_trajectory
```
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

from ik_service.errors import InvalidOptions
from ik_service.ros2 import rmw

CONTROLLER_KINDS = {"forward": "commands", "jtc": "joint_trajectory"}
"""Controller kind -> the topic under the controller's name it subscribes to."""


@dataclass(frozen=True)
class Group:
    """A MoveIt group served by one model: ``tip`` None is the model's default tip."""

    model: str
    tip: str | None = None
    base_frame: str | None = None


@dataclass(frozen=True)
class Controller:
    """A ros2_control sink: ``kind`` ``forward`` or ``jtc``, its topic and joint order."""

    name: str
    kind: str
    topic: str
    joints: tuple[str, ...] | None = None


@dataclass
class Ros2Config:
    """The adapter's settings (see the module docstring for the TOML form)."""

    domain_id: int = 0
    node_name: str = "ik_service"
    namespace: str = "/"
    compute_ik: str = "~/compute_ik"
    compute_fk: str = "~/compute_fk"
    joint_states: str = "/joint_states"
    groups: dict[str, Group] = field(default_factory=dict)
    controllers: dict[str, Controller] = field(default_factory=dict)

    def service_name(self, which: str) -> str:
        """The fully qualified name of ``compute_ik`` or ``compute_fk``."""
        return rmw.resolve(getattr(self, which), self.namespace, self.node_name)

    def group(self, name: str, models: list[str]) -> Group | None:
        """The group ``name``: configured, else a model id with its default tip, else None."""
        if name in self.groups:
            return self.groups[name]
        return Group(name) if name in models else None

    @classmethod
    def from_table(cls, table: dict[str, Any] | None) -> Ros2Config:
        """Build and check from the TOML table (InvalidOptions naming the bad key)."""
        t = dict(table or {})
        t.pop("enabled", None)
        known = {
            "domain_id",
            "node_name",
            "namespace",
            "joint_states",
            "services",
            "groups",
            "controllers",
        }
        _no_unknown(t, known, "[ros2]")
        env = os.environ.get("ROS_DOMAIN_ID", "")
        cfg = cls(domain_id=int(env) if env.isdigit() else 0)
        if "domain_id" in t:
            cfg.domain_id = t["domain_id"]
        if not isinstance(cfg.domain_id, int) or not 0 <= cfg.domain_id <= 232:
            raise InvalidOptions(
                f"ros2.domain_id must be an integer in [0, 232], got {cfg.domain_id!r}"
            )
        for key in ("node_name", "namespace", "joint_states"):
            if key in t:
                setattr(cfg, key, _string(t[key], f"ros2.{key}"))
        services = dict(t.get("services", {}))
        _no_unknown(services, {"compute_ik", "compute_fk"}, "[ros2.services]")
        for key, value in services.items():
            setattr(cfg, key, _string(value, f"ros2.services.{key}"))
        try:
            rmw.check_name(cfg.node_name, "ros2.node_name")
            if "/" in cfg.node_name:
                raise ValueError(f"ros2.node_name {cfg.node_name!r} must not contain '/'")
            if rmw.strip_slashes(cfg.namespace):
                rmw.check_name(cfg.namespace, "ros2.namespace")
            for which in ("compute_ik", "compute_fk"):
                cfg.service_name(which)
            rmw.check_name(cfg.joint_states, "ros2.joint_states")
        except ValueError as exc:
            raise InvalidOptions(str(exc)) from exc
        for gname, g in dict(t.get("groups", {})).items():
            g = dict(g)
            _no_unknown(g, {"model", "tip", "base_frame"}, f"[ros2.groups.{gname}]")
            if "model" not in g:
                raise InvalidOptions(f"ros2.groups.{gname} needs a 'model' (a model id)")
            cfg.groups[gname] = Group(
                _string(g["model"], f"ros2.groups.{gname}.model"),
                _string(g["tip"], f"ros2.groups.{gname}.tip") if "tip" in g else None,
                _string(g["base_frame"], f"ros2.groups.{gname}.base_frame")
                if "base_frame" in g
                else None,
            )
        for cname, c in dict(t.get("controllers", {})).items():
            cfg.controllers[cname] = _controller(cname, dict(c), cfg)
        return cfg


def _controller(name: str, c: dict[str, Any], cfg: Ros2Config) -> Controller:
    where = f"ros2.controllers.{name}"
    _no_unknown(c, {"kind", "joints", "topic"}, f"[{where}]")
    kind = c.get("kind", "forward")
    if kind not in CONTROLLER_KINDS:
        valid = sorted(CONTROLLER_KINDS)
        raise InvalidOptions(f"{where}.kind must be one of {valid}, got {kind!r}")
    topic = c.get("topic", f"/{name}/{CONTROLLER_KINDS[kind]}")
    try:
        topic = rmw.resolve(_string(topic, f"{where}.topic"), cfg.namespace, cfg.node_name)
    except ValueError as exc:
        raise InvalidOptions(f"{where}.topic: {exc}") from exc
    joints = c.get("joints")
    if joints is not None and (
        not isinstance(joints, list) or not joints or not all(isinstance(j, str) for j in joints)
    ):
        raise InvalidOptions(f"{where}.joints must be a non-empty list of joint names")
    return Controller(name, kind, topic, None if joints is None else tuple(joints))


def _string(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise InvalidOptions(f"{where} must be a non-empty string, got {value!r}")
    return value


def _no_unknown(table: dict[str, Any], valid: set[str], where: str) -> None:
    unknown = set(table) - valid
    if unknown:
        raise InvalidOptions(f"unknown {where} keys {sorted(unknown)}; valid: {sorted(valid)}")


__all__ = ["CONTROLLER_KINDS", "Controller", "Group", "Ros2Config"]
