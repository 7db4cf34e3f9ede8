"""MoveIt request mapping without zenoh: every input bounded before a solve request exists."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("rosbags")

from hypothesis import given, settings
from hypothesis import strategies as st

from ik_service.models import Registry
from ik_service.ros2 import moveit
from ik_service.ros2.cdr import Codec
from ik_service.ros2.config import Ros2Config
from ik_service.wire.config import Limits

IK = "moveit_msgs/srv/GetPositionIK_Request"
CODEC = Codec([IK])
REGISTRY = Registry.with_presets(["panda"])
PANDA = REGISTRY.get("panda")
CFG = Ros2Config.from_table({"groups": {"panda_arm": {"model": "panda"}}})

finite_or_not = st.floats(allow_nan=True, allow_infinity=True, width=64)


def request(names: list[str], positions: list[float], sec: int = 0, nanosec: int = 0) -> object:
    req = CODEC.new(IK)
    r = req.ik_request
    r.group_name = "panda_arm"
    r.pose_stamped.pose.position.x = 0.4
    r.pose_stamped.pose.orientation.w = 1.0
    r.robot_state.joint_state.name = names
    r.robot_state.joint_state.position = np.array(positions, dtype=float)
    r.timeout.sec, r.timeout.nanosec = sec, nanosec
    return req


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(st.sampled_from([*PANDA.joint_names, "other_joint"]), finite_or_not),
             max_size=10),
    st.integers(-(2**31), 2**31 - 1),
    st.integers(0, 2**32 - 1),
)  # fmt: skip
def test_seed_and_timeout_are_bounded_or_refused(pairs: list, sec: int, nanosec: int) -> None:
    names = [n for n, _ in pairs]
    positions = [x for _, x in pairs]
    limits = Limits()
    try:
        call = moveit.ik_call(request(names, positions, sec, nanosec), CFG, REGISTRY, limits)
    except moveit.Refusal as exc:
        assert exc.code == moveit.MoveItCode.INVALID_ROBOT_STATE
        assert any(not math.isfinite(x) for x in positions)
        return
    assert 0 < call.request["timeout_ms"] <= limits.max_timeout_ms
    seed = call.request.get("seed")
    if seed is not None:
        values = np.array(seed["position"])
        assert seed["name"] == PANDA.joint_names
        assert np.all(np.isfinite(values)) and PANDA.within_limits(values)


def test_mismatched_joint_state_is_an_invalid_robot_state() -> None:
    req = request(["panda_joint1", "panda_joint2"], [0.1])
    with pytest.raises(moveit.Refusal) as info:
        moveit.ik_call(req, CFG, REGISTRY, Limits())
    assert info.value.code == moveit.MoveItCode.INVALID_ROBOT_STATE


def test_service_codes_become_moveit_codes() -> None:
    assert moveit.moveit_code(1) == 1
    assert moveit.moveit_code(-31) == -31
    assert moveit.moveit_code(-6) == -31  # timed out: as MoveIt's kinematics plugins report it
    assert moveit.moveit_code(-1003) == 99999  # BUSY: a project code, FAILURE for MoveIt
    assert moveit.moveit_code(-1010) == -17  # a bad joint name: the robot state is at fault


def test_local_query_answers_exactly_once() -> None:
    from ik_service.ros2.adapter import LocalQuery

    got: list[bytes | None] = []
    q = LocalQuery(b"\x80", "ab" * 16, got.append)
    assert q.payload.to_bytes() == b"\x80" and q.source_info.source_id.zid == "ab" * 16
    q.reply(None, b"one")
    q.reply(None, b"two")
    q.drop()
    assert got == [b"one"]
    dropped: list[bytes | None] = []
    LocalQuery(b"", "c", dropped.append).drop()
    assert dropped == [None]  # unanswered: the adapter still replies (FAILURE)
