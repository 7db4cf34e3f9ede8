"""Own robots: joints off the tips' chains locked, measured values clamped within a tolerance."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numba import njit
from tests.unit import urdfs

from ik_service.errors import FrameNotFound, InvalidSeed, JointNotFound
from ik_service.models import load_preset, model_from_urdf, robots_dir
from ik_service.solver import FrameTask, IKSolver, SolveOptions

TIAGO = robots_dir() / "tiago_description/robots/tiago.urdf"
ARM = [f"arm_{i}_joint" for i in range(1, 8)]

# Two branches from the base: an arm (a1, a2 to the tip) and a head (h1).
BRANCHED = urdfs.robot(
    "branched",
    [
        ("a1", "revolute", "base", "l1", "0 0 0.1", "0 0 1"),
        ("a2", "revolute", "l1", "tip", "0 0 0.3", "0 1 0"),
        ("h1", "revolute", "base", "head", "0 0 0.5", "0 0 1"),
    ],
)


@pytest.fixture(scope="module")
def tiago():
    return model_from_urdf("tiago", TIAGO.read_text(), "arm_7_link")


def test_tiago_keeps_only_the_torso_and_arm(tiago):
    assert tiago.joint_names == ["torso_lift_joint", *ARM]
    for gone in ("head_1_joint", "head_2_joint", "wheel_left_joint", "wheel_right_joint"):
        assert gone not in tiago.joint_names
    assert not any(n.startswith("hand_") for n in tiago.joint_names)


def test_tiago_chain_is_pinocchios(tiago):
    from ik_service.numerics.chain import fk_chain

    rng = np.random.default_rng(3)
    q = tiago.random_values(rng)
    target = tiago.fk(q, "arm_7_link")
    chain = tiago.chain("arm_7_link").copy()  # the compiled kernel's chain: Pinocchio's pose
    m = len(chain.index)
    R, p = np.empty((3, 3)), np.empty(3)
    ws = (np.empty((m, 3)), np.empty((m, 3)), np.empty((7, 3)))
    x = q[chain.index]
    fk_chain(chain.placement, chain.axis, chain.kind, chain.tip_placement, x, R, p, *ws)
    np.testing.assert_allclose(p, target.translation, atol=1e-9)
    np.testing.assert_allclose(R, target.rotation, atol=1e-9)


def test_tiago_solves(tiago):
    rng = np.random.default_rng(3)
    target = tiago.fk(tiago.random_values(rng), "arm_7_link")
    options = SolveOptions(timeout_ms=10_000, max_restarts=200, rng_seed=0)
    result = IKSolver(tiago).solve(target, options=options)
    assert result.success, result
    assert tiago.within_limits(result.values, tol=0.0)


@njit(cache=False)
def _leave_nan_on_the_heap(rows: int, cols: int, count: int) -> int:  # pragma: no cover - compiled
    """Allocate ``count`` NaN-filled (rows, cols) arrays in compiled code and free them.

    The next compiled ``np.empty`` of that size gets their memory back (the allocator reuses freed
    blocks): the state a process is in after other work (another model's session or solves).
    """
    held = [np.full((rows, cols), np.nan) for _ in range(count)]
    return len(held)


def test_tiago_solves_after_other_work_left_nan_on_the_heap(tiago):
    """A model with a prismatic joint (TIAGo's torso) solves whatever freed memory holds.

    The compiled searches allocate their Jacobians with ``np.empty``; the linearisation must write
    every entry (a prismatic column's rotation rows are 0). Before it did, this sequence (a solve
    on another model, NaN left where the next Jacobians are allocated, a TIAGo solve) ended every
    attempt of the plain search after one iteration; the multi-tip search allocates its Jacobian
    the same way and is checked alike.
    """
    options = SolveOptions(timeout_ms=10_000, max_restarts=50, rng_seed=0)
    rng = np.random.default_rng(3)
    panda = load_preset("panda")
    assert IKSolver(panda).solve(panda.fk(panda.random_values(rng)), options=options).success
    solver = IKSolver(tiago)
    n = len(tiago.joint_names)
    for _ in range(3):
        target = tiago.fk(tiago.random_values(rng), "arm_7_link")
        _leave_nan_on_the_heap(6, n, 64)
        result = solver.solve(target, options=options)
        assert result.success, result
        assert result.iterations > result.restarts + 1  # attempts iterate, not stop at once
        _leave_nan_on_the_heap(6, n, 64)
        tasks = solver.solve_tasks([FrameTask("arm_7_link", target)], options=options)
        assert tasks.success, tasks


def test_unlock_and_lock_change_the_chain():
    assert model_from_urdf("b", BRANCHED, "tip").joint_names == ["a1", "a2"]
    assert model_from_urdf("b", BRANCHED, "tip", unlock=["h1"]).joint_names == ["a1", "a2", "h1"]
    assert model_from_urdf("b", BRANCHED, "tip", ["a1"]).joint_names == ["a2"]
    assert model_from_urdf("b", BRANCHED, "tip", tips=["head"]).joint_names == ["a1", "a2", "h1"]
    with pytest.raises(JointNotFound, match="nope"):
        model_from_urdf("b", BRANCHED, "tip", unlock=["nope"])
    with pytest.raises(FrameNotFound, match=r"'nowhere'.*tip"):
        model_from_urdf("b", BRANCHED, "nowhere")


@settings(max_examples=60, deadline=None)
@given(
    joint=st.integers(0, 1),
    side=st.sampled_from([-1.0, 1.0]),
    frac=st.floats(0.0, 3.0, allow_nan=False),
    tol=st.sampled_from([1e-6, 1e-4, 1e-2]),
)
def test_values_within_the_tolerance_are_clamped_beyond_refused(joint, side, frac, tol):
    robot = model_from_urdf("b", BRANCHED, "tip", measured_tolerance=tol)
    values = robot.mid_values()
    bound = robot.upper[joint] if side > 0 else robot.lower[joint]
    values[joint] = bound + side * frac * tol
    if frac <= 0.999:
        out = robot.check_values(values, "state joints")
        assert out[joint] == bound
        assert robot.within_limits(out, tol=0.0)
        named = robot.values_from_named(robot.joint_names, values.tolist(), "seed")
        assert named[joint] == bound
    elif frac >= 1.001:
        with pytest.raises(InvalidSeed) as info:
            robot.check_values(values, "state joints")
        message = info.value.message
        assert robot.joint_names[joint] in message
        assert f"{tol:g}" in message and "limits" in message


def test_fk_and_solver_take_a_seed_just_outside_a_limit(tiago):
    seed = tiago.mid_values()
    seed[0] = tiago.upper[0] + 5e-5
    clamped = tiago.check_values(seed)
    assert clamped[0] == tiago.upper[0]
    target = tiago.fk(clamped, "arm_7_link")
    result = IKSolver(tiago).solve(target, seed=seed, options=SolveOptions(timeout_ms=10_000))
    assert result.success and tiago.within_limits(result.values, tol=0.0)
    assert math.isfinite(result.position_residual)


def test_the_wire_handlers_clamp_within_the_configured_tolerance():
    from ik_service.models import Registry
    from ik_service.wire import codec, handlers
    from ik_service.wire.config import Limits

    limits = Limits(measured_tolerance=1e-3)
    registry = Registry()
    request = {"urdf": BRANCHED, "tip": "tip", "unlock": ["h1"]}
    robot = handlers.register(registry, "b", request, limits)
    assert robot.measured_tolerance == 1e-3 and robot.joint_names == ["a1", "a2", "h1"]
    names = robot.joint_names
    near = {"name": names, "position": [2.0005, 0.0, -2.0009]}  # limits are +-2
    far = {"name": names, "position": [2.002, 0.0, 0.0]}
    assert handlers.fk(robot, {"joints": near})["pose"]["position"]
    assert handlers.seed(robot, {"seed": near}).tolist() == [2.0, 0.0, -2.0]
    _, values = codec.state_values(robot, {"seq": 3, "joints": near})
    assert values.tolist() == [2.0, 0.0, -2.0]
    for call in (
        lambda: handlers.fk(robot, {"joints": far}),
        lambda: codec.state_values(robot, {"seq": 4, "joints": far}),
    ):
        with pytest.raises(InvalidSeed, match=r"2\.002 of joint 'a1'.*\[-2, 2\].*0\.001"):
            call()


def test_unlock_enters_the_registration_hash_only_when_given():
    from ik_service.wire.records import Record, Registration

    plain = Registration.of({"urdf": BRANCHED, "tip": "tip"})
    assert b"unlock" not in plain.canonical()  # records stored before unlock keep their hash
    wide = Registration.of({"urdf": BRANCHED, "tip": "tip", "unlock": ["h1"]})
    assert wide.sha256 != plain.sha256 and wide.request()["unlock"] == ["h1"]
    again = Record.from_wire(Record("b", 1, wide).to_json(), "b", trust=True)
    assert again.registration == wide
