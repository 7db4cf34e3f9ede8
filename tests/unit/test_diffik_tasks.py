"""Session cores with stacked tasks: a posture in the null space (panda), two tips (baxter)."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from ik_service.diffik import DiffIK, SessionParams
from ik_service.diffik.tasks import SessionTasks
from ik_service.diffik.tick import warmup
from ik_service.errors import FrameNotFound, InvalidOptions, InvalidSeed
from ik_service.models import load_preset

PANDA = load_preset("panda")
BAXTER = load_preset("baxter")
REST = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
ELBOW = PANDA.model.getFrameId("panda_link4")


def elbow(q: np.ndarray) -> np.ndarray:
    data = PANDA.thread_data()
    pin.framesForwardKinematics(PANDA.model, data, PANDA.to_q(q))
    return data.oMf[ELBOW].translation.copy()


def track_loop(
    tasks: SessionTasks | None, solver: str, seconds: float = 60.0, rate: float = 100.0
) -> np.ndarray:
    """Track a closed tip path (period 8 s) from the rest posture for ``seconds`` of simulated
    time; the elbow's distance from its rest position [m] at the start of every period (where
    the target is back at its start: all of that distance is null-space motion)."""
    warmup()
    core = DiffIK(PANDA, SessionParams(rate_hz=rate, solver=solver), REST)
    core.set_tasks(tasks)
    home, e0 = PANDA.fk(REST), elbow(REST)
    period, amp, dt = 8.0, 0.15, 1.0 / rate
    w, per = 2 * math.pi / period, round(period * rate)
    drift = []
    for k in range(round(seconds * rate) + 1):
        if k % per == 0:
            drift.append(float(np.linalg.norm(elbow(core.q) - e0)))
        t = k * dt
        dp = amp * np.array(
            [0.5 * (1 - math.cos(w * t)), math.sin(w * t), 0.5 * math.sin(2 * w * t)]
        )
        R = pin.exp3(np.array([0.4 * math.sin(w * t), 0.4 * (1 - math.cos(w * t)), 0.0]))
        info = core.track(pin.SE3(R @ home.rotation, home.translation + dp), None, dt)
        assert info.fault == 0
        assert PANDA.within_limits(core.q, tol=0.0)
    return np.array(drift)


@pytest.mark.parametrize("solver", ["dls", "qp"])
def test_a_posture_keeps_the_null_space_motion_bounded_over_60_s(solver):
    free = track_loop(None, solver)
    kept = track_loop(SessionTasks(posture=REST, posture_gain=1.0), solver)
    assert len(free) == len(kept) == 8
    # without the posture the elbow wanders further every period; with it, it stays put
    assert free[-1] > 3 * free[1] and free[-1] > 0.1
    assert kept.max() < 0.02
    assert kept[-1] <= kept[1] + 1e-3
    assert kept[-1] < free[-1] / 10


def test_two_tips_of_baxter_are_steered_at_once():
    warmup()
    q0 = BAXTER.mid_values()
    core = DiffIK(BAXTER, SessionParams(tip="left_gripper", rate_hz=200.0), q0)
    core.set_tasks(SessionTasks(tips=(("right_gripper", 1.0),)))
    left, right = BAXTER.fk(q0, "left_gripper"), BAXTER.fk(q0, "right_gripper")
    left_goal = pin.SE3(left.rotation, left.translation + np.array([0.05, 0.0, 0.05]))
    right_goal = pin.SE3(right.rotation, right.translation + np.array([0.0, -0.05, -0.05]))
    assert core.tasks is not None and list(core.tasks.tips) == ["right_gripper"]
    core.tasks.set_target("right_gripper", right_goal.rotation, right_goal.translation)
    for _ in range(400):  # 2 s
        info = core.track(left_goal, None, 1.0 / 200.0)
        assert info.fault == 0
    for tip, goal in (("left_gripper", left_goal), ("right_gripper", right_goal)):
        pose = BAXTER.fk(core.q, tip)
        assert np.linalg.norm(pose.translation - goal.translation) < 1e-3
        assert np.linalg.norm(pin.log3(goal.rotation @ pose.rotation.T)) < 1e-3


def test_without_tasks_the_plain_tick_is_used_and_bad_tasks_are_refused():
    core = DiffIK(PANDA, SessionParams(), REST)
    assert core.tasks is None
    core.set_tasks(SessionTasks(posture=REST))
    core.set_tasks(None)
    assert core.tasks is None
    with pytest.raises(FrameNotFound):
        core.set_tasks(SessionTasks(tips=(("nose", 1.0),)))
    with pytest.raises(InvalidOptions, match="once"):
        core.set_tasks(SessionTasks(tips=((core.tip, 1.0),)))
    with pytest.raises(InvalidSeed, match="posture"):
        core.set_tasks(SessionTasks(posture=np.zeros(3)))
    with pytest.raises(InvalidOptions, match="posture_gain"):
        SessionTasks(posture=REST, posture_gain=-1.0)
    with pytest.raises(InvalidOptions, match="weight"):
        SessionTasks(tips=(("panda_hand", 0.0),))
    core.set_tasks(SessionTasks(posture=REST))
    assert core.tasks is not None
    with pytest.raises(InvalidOptions, match="not steered"):
        core.tasks.set_target("panda_hand", np.eye(3), np.zeros(3))


def test_further_tip_targets_are_bounded_before_the_tick():
    from ik_service.diffik.records import TipTarget
    from ik_service.errors import InvalidTarget

    core = DiffIK(BAXTER, SessionParams(tip="left_gripper"), BAXTER.mid_values())
    core.set_tasks(SessionTasks(tips=(("right_gripper", 1.0),)))
    assert core.tasks is not None
    near = BAXTER.fk(BAXTER.mid_values(), "right_gripper")
    core.tasks.check([TipTarget("right_gripper", near.rotation, near.translation)])
    with pytest.raises(InvalidTarget, match="from the base"):
        core.tasks.check([TipTarget("right_gripper", np.eye(3), np.array([1e6, 0.0, 0.0]))])
    with pytest.raises(InvalidTarget, match="not steered"):
        core.tasks.check([TipTarget("head", np.eye(3), np.zeros(3))])
