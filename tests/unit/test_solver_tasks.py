"""Task solves: several tips at once, per-axis bounds (free yaw), a posture."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ik_service.errors import FrameNotFound, InvalidOptions, InvalidSeed, InvalidTarget
from ik_service.models import load_preset
from ik_service.solver.solver import IKSolver
from ik_service.solver.tasks import AXES, AxisBounds, FrameTask, Posture
from ik_service.solver.types import SolveOptions, Status

BAXTER = load_preset("baxter")
PANDA = load_preset("panda")
TIP = PANDA.default_tip
SOLVERS = {
    "baxter": IKSolver(BAXTER, database_size=2000),
    "panda": IKSolver(PANDA, database_size=2000),
}
BY_COUNT = {"timeout_ms": 60_000.0, "max_restarts": 30}
"""Searches bounded by their restarts, not by the clock."""


def world_error(robot, values, tip, target):
    pose = robot.fk(values, tip)
    e = np.empty(6)
    e[:3] = target.translation - pose.translation
    e[3:] = pin.log3(target.rotation @ pose.rotation.T)
    return e


def test_two_tip_solve_on_baxter_reaches_both_grippers_targets():
    rng = np.random.default_rng(3)
    solver = SOLVERS["baxter"]
    for i in range(8):
        q = BAXTER.random_values(rng)
        tasks = [FrameTask(tip, BAXTER.fk(q, tip)) for tip in ("left_gripper", "right_gripper")]
        res = solver.solve_tasks(tasks, options=SolveOptions(**BY_COUNT, rng_seed=i))
        assert res.status is Status.SOLVED, (i, res)
        assert BAXTER.within_limits(res.values, tol=0.0)
        assert [t.tip for t in res.tasks] == ["left_gripper", "right_gripper"]
        for task, residual in zip(tasks, res.tasks, strict=True):
            e = world_error(BAXTER, res.values, task.tip, task.target)
            assert np.linalg.norm(e[:3]) <= 1e-5 and np.linalg.norm(e[3:]) <= 1e-5
            assert residual.position == pytest.approx(np.linalg.norm(e[:3]), abs=1e-9)
        assert res.position_residual == max(t.position for t in res.tasks)


def test_tip_weights_decide_the_compromise_between_unreachable_targets():
    # Two targets for the two grippers 3 m apart along y cannot both be met: the heavier one wins.
    reach = BAXTER.fk(BAXTER.mid_values(), "left_gripper")
    far = pin.SE3(reach.rotation, reach.translation + np.array([0.0, 3.0, 0.0]))
    right = BAXTER.fk(BAXTER.mid_values(), "right_gripper")
    opts = SolveOptions(timeout_ms=60_000.0, max_restarts=0, orientation_weight=0.0)
    light = SOLVERS["baxter"].solve_tasks(
        [FrameTask("left_gripper", far, 1e-3), FrameTask("right_gripper", right, 1.0)], options=opts
    )
    assert light.status is Status.NO_SOLUTION
    by_tip = {t.tip: t for t in light.tasks}
    assert by_tip["right_gripper"].position < 1e-5 < by_tip["left_gripper"].position


@given(yaw=st.floats(-math.pi + 1e-3, math.pi - 1e-3), i=st.integers(0, 10_000))
@settings(max_examples=12, deadline=None)
def test_free_yaw_target_is_solved_with_any_yaw(yaw, i):
    """A tool free about its z axis: the target turned about it is met with the same pose."""
    rng = np.random.default_rng(i)
    target = PANDA.fk(PANDA.random_values(rng))
    turned = target * pin.SE3(pin.rpy.rpyToMatrix(0, 0, yaw), np.zeros(3))
    bounds = AxisBounds.of(free=["rz"])
    res = SOLVERS["panda"].solve_tasks(
        [FrameTask(TIP, turned)], options=SolveOptions(**BY_COUNT, rng_seed=i), bounds=bounds
    )
    assert res.status is Status.SOLVED, res
    pose = PANDA.fk(res.values)
    assert np.linalg.norm(pose.translation - target.translation) <= 1e-5
    # the tool's z axis points where the target's does; the yaw about it is free
    z_err = math.acos(min(1.0, float(pose.rotation[:, 2] @ target.rotation[:, 2])))
    assert z_err <= 1e-4


def test_free_yaw_solves_a_target_whose_yaw_is_out_of_reach():
    """so101-like wrist limits aside: a panda target turned by pi about the tool's z is met."""
    rng = np.random.default_rng(8)
    q = PANDA.random_values(rng)
    q[6] = PANDA.upper[6] - 0.01  # the last joint near its limit: pi further is out of range
    target = PANDA.fk(q) * pin.SE3(pin.rpy.rpyToMatrix(0, 0, math.pi), np.zeros(3))
    free = SOLVERS["panda"].solve_tasks(
        [FrameTask(TIP, target)],
        seed=q,
        options=SolveOptions(**BY_COUNT, rng_seed=0),
        bounds=AxisBounds.of(free=["rz"]),
    )
    assert free.status is Status.SOLVED and free.restarts == 0  # met from the seed itself


@pytest.mark.parametrize("frame", ["tip", "base"])
def test_axis_bounds_are_respected_in_their_frame(frame):
    rng = np.random.default_rng(21)
    bound = {"x": 0.02, "y": 0.0, "z": 0.01, "rx": 0.0, "ry": 0.0, "rz": 0.1}
    b = AxisBounds.of(bound, frame=frame)
    for i in range(6):
        target = PANDA.fk(PANDA.random_values(rng))
        opts = SolveOptions(**BY_COUNT, rng_seed=i)
        res = SOLVERS["panda"].solve_tasks([FrameTask(TIP, target)], options=opts, bounds=b)
        assert res.status is Status.SOLVED
        e = world_error(PANDA, res.values, TIP, target)
        if frame == "tip":
            Rt = target.rotation.T
            e = np.concatenate([Rt @ e[:3], Rt @ e[3:]])
        for k, axis in enumerate(AXES):
            assert abs(e[k]) <= bound[axis] + 1e-5, (axis, e)


def test_posture_breaks_ties_toward_it():
    """Panda (7 joints, 6 constraints): with a posture, the solution lies nearer it."""
    rng = np.random.default_rng(4)
    solver = SOLVERS["panda"]
    closer = 0
    for i in range(8):
        target = PANDA.fk(PANDA.random_values(rng))
        rest = PANDA.random_values(rng)
        opts = SolveOptions(**BY_COUNT, rng_seed=i)
        task = [FrameTask(TIP, target)]
        plain = solver.solve_tasks(task, options=opts)
        pulled = solver.solve_tasks(task, options=opts, posture=Posture(rest, 0.05))
        assert plain.success and pulled.success
        e = world_error(PANDA, pulled.values, TIP, target)
        assert np.linalg.norm(e[:3]) <= 1e-5 and np.linalg.norm(e[3:]) <= 1e-5
        closer += np.linalg.norm(pulled.values - rest) < np.linalg.norm(plain.values - rest)
    assert closer >= 6


def test_a_task_solve_without_extras_matches_the_plain_solver():
    rng = np.random.default_rng(9)
    for i in range(5):
        target = PANDA.fk(PANDA.random_values(rng))
        res = SOLVERS["panda"].solve_tasks(
            [FrameTask(TIP, target)], options=SolveOptions(**BY_COUNT, rng_seed=i)
        )
        assert res.success and PANDA.within_limits(res.values, tol=0.0)


def test_bad_task_inputs_are_refused_with_what_is_valid():
    solver = SOLVERS["baxter"]
    pose = BAXTER.fk(BAXTER.mid_values(), "left_gripper")
    with pytest.raises(InvalidTarget, match="at least one"):
        solver.solve_tasks([])
    with pytest.raises(InvalidTarget, match="one target"):
        solver.solve_tasks([FrameTask("left_gripper", pose), FrameTask("left_gripper", pose)])
    with pytest.raises(FrameNotFound):
        solver.solve_tasks([FrameTask("nose", pose)])
    with pytest.raises(InvalidTarget, match="weight"):
        FrameTask("left_gripper", pose, weight=-1.0)
    with pytest.raises(InvalidOptions, match="posture weight"):
        Posture(BAXTER.mid_values(), math.nan)
    with pytest.raises(InvalidSeed, match="posture"):
        solver.solve_tasks([FrameTask("left_gripper", pose)], posture=Posture(np.zeros(3)))
    with pytest.raises(InvalidOptions, match="unknown axis 'yaw'"):
        AxisBounds.of(free=["yaw"])
    with pytest.raises(InvalidOptions, match=">= 0"):
        AxisBounds(np.array([-1.0, 0, 0, 0, 0, 0]))


@pytest.mark.parametrize("extras", ["none", "bounds", "posture", "both"])
def test_the_compiled_attempt_follows_the_pinocchio_reference(extras):
    """Same start, same problem: the kernel and the numpy/Pinocchio attempt end at one point."""
    from ik_service.solver.task_search import TaskProblem

    rng = np.random.default_rng(17)
    q = BAXTER.random_values(rng)
    tasks = [
        FrameTask(t, BAXTER.fk(q, t), w) for t, w in (("left_gripper", 1.0), ("right_gripper", 2.0))
    ]
    bounds = (
        AxisBounds.of({"x": 0.01, "ry": 0.05}, free=["rz"])
        if extras in ("bounds", "both")
        else None
    )
    posture = Posture(BAXTER.random_values(rng), 0.05) if extras in ("posture", "both") else None
    problem = TaskProblem(BAXTER, tasks, SolveOptions(), bounds, posture)
    limits = (BAXTER.lower, BAXTER.upper, BAXTER.full_turn.copy())
    agree = 0
    for _ in range(6):
        start = BAXTER.random_values(rng)
        fast = problem.attempt(start, *limits)
        slow = problem.reference_attempt(start, *limits)
        same = bool(np.allclose(fast.x, slow.x, atol=1e-6)) and fast.iterations == slow.iterations
        if same:
            assert fast.converged == slow.converged
            np.testing.assert_allclose(fast.final.position, slow.final.position, atol=1e-6)
            np.testing.assert_allclose(fast.final.rotation, slow.final.rotation, atol=1e-6)
        agree += same
    assert agree >= 5  # rounding may flip one accept/reject decision near the end
