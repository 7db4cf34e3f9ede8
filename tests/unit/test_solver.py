import itertools
import math
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ik_service.errors import FrameNotFound, InvalidOptions, InvalidSeed, InvalidTarget
from ik_service.models import load_preset, model_from_urdf
from ik_service.solver import kernel, reference
from ik_service.solver.lm import LM_RECORD
from ik_service.solver.solver import IKSolver
from ik_service.solver.types import SolveOptions, Status, make_pose, pose_to_lists

from .urdfs import MIXED, PLANAR, WHEEL

ROBOTS = {name: load_preset(name) for name in ("panda", "ur5", "z1", "so101", "baxter")}
SOLVERS = {name: IKSolver(model, database_size=4000) for name, model in ROBOTS.items()}
MIXED_MODEL = model_from_urdf("mixed", MIXED, "tool")
MIXED_SOLVER = IKSolver(MIXED_MODEL, database_size=4000)
for _solver in [*SOLVERS.values(), MIXED_SOLVER]:
    _solver.warm_up()  # compile every kernel path before anything is timed
BY_COUNT: dict[str, Any] = {"timeout_ms": 60_000.0, "max_restarts": 50, "rng_seed": 0}
"""A search bounded by its restarts, not by the clock: the same on any machine."""
GENEROUS = SolveOptions(**{**BY_COUNT, "rng_seed": 1})


def world_residual(model, values, target, tip=None):
    pose = model.fk(values, tip)
    return (
        float(np.linalg.norm(target.translation - pose.translation)),
        float(np.linalg.norm(pin.log3(target.rotation @ pose.rotation.T))),
    )


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_reachable_targets_are_solved_within_limits(name):
    model, solver = ROBOTS[name], SOLVERS[name]
    rng = np.random.default_rng(11)
    for i in range(30):
        target = model.fk(model.random_values(rng))
        res = solver.solve(target, options=SolveOptions(**{**BY_COUNT, "rng_seed": i}))
        assert res.status is Status.SOLVED, (i, res)
        assert model.within_limits(res.values, tol=0.0)
        pe, re = world_residual(model, res.values, target)
        assert pe <= 1e-5 and re <= 1e-5
        assert res.position_residual == pytest.approx(pe, abs=1e-9)
        assert res.rotation_residual == pytest.approx(re, abs=1e-9)
        assert res.joint_names == model.joint_names


def test_convergence_near_a_solution_takes_few_iterations():
    model, solver = ROBOTS["panda"], SOLVERS["panda"]
    rng = np.random.default_rng(5)
    for _ in range(20):
        q = model.mid_values() + rng.uniform(-0.5, 0.5, model.n)
        q = np.clip(q, model.lower + 0.05, model.upper - 0.05)
        seed = np.clip(q + rng.normal(scale=0.01, size=model.n), model.lower, model.upper)
        res = solver.solve(model.fk(q), seed=seed, options=GENEROUS)
        assert res.success and res.restarts == 0 and res.iterations <= 5


def test_first_start_resumes_a_search_after_the_starts_already_tried():
    model, solver = ROBOTS["panda"], SOLVERS["panda"]
    q = model.mid_values()
    target = model.fk(q)
    assert solver.solve(target, seed=q, options=GENEROUS).iterations == 0  # the seed solves it
    resumed = solver.solve(target, seed=q, options=SolveOptions(first_start=1, **BY_COUNT))
    assert resumed.success and resumed.iterations > 0  # the seed was not tried again
    past_db = solver.solve(
        target,
        seed=q,
        options=SolveOptions(first_start=7, record=True, **{**BY_COUNT, "rng_seed": 3}),
    )
    assert past_db.success and model.within_limits(past_db.values, tol=0.0)
    out_of_starts = solver.solve(
        target, seed=q, options=SolveOptions(first_start=7, max_restarts=0, timeout_ms=60_000.0)
    )
    assert out_of_starts.status is Status.NO_SOLUTION and out_of_starts.iterations == 0
    assert out_of_starts.position_residual == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(InvalidOptions, match="first_start"):
        SolveOptions(first_start=-1)


def test_trace_numbers_every_attempt():
    solver = SOLVERS["panda"]
    far = pin.SE3(np.eye(3), np.array([2.0, 0.0, 0.5]))
    res = solver.solve(far, options=SolveOptions(record=True, max_restarts=9, timeout_ms=60_000.0))
    assert res.restarts == 9
    assert sorted({r.attempt for r in res.trace}) == list(range(10))


def test_error_decreases_along_the_recorded_trace():
    model, solver = ROBOTS["ur5"], SOLVERS["ur5"]
    target = model.fk(model.mid_values() + 0.3)
    res = solver.solve(target, options=SolveOptions(record=True, **BY_COUNT))
    first = [r for r in res.trace if r.attempt == 0]
    assert res.success and len(first) == res.iterations + 1
    errs = [r.position_error + r.rotation_error for r in first]
    assert all(b <= a for a, b in itertools.pairwise(errs))
    assert all(r.damping > 0 for r in first)


def test_kernel_and_pinocchio_reference_take_the_same_iterates():
    opts = SolveOptions()
    for name in ("panda", "ur5"):
        model = ROBOTS[name]
        solver = SOLVERS[name]
        ctx = solver._tip(None)
        c = ctx.chain
        rng = np.random.default_rng(2)
        for _ in range(10):
            target = model.fk(model.random_values(rng))
            start = model.random_values(rng)
            ref = reference.lm_attempt(model, ctx.frame_id, target, start, opts, solver._wrap)
            x = start[c.index].copy()
            conv, its, _pe, _re, _ = kernel.lm_attempt(
                c.placement,
                c.axis,
                c.kind,
                c.tip_placement,
                c.lower,
                c.upper,
                c.wrap,
                np.ascontiguousarray(target.translation),
                np.ascontiguousarray(target.rotation),
                opts.kernel_record,
                LM_RECORD,
                x,
                np.empty((0, 4)),
                0,
                0,
            )
            assert bool(conv) == ref.converged
            assert its == ref.iterations
            assert np.allclose(x, ref.values[c.index], atol=1e-7)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    name=st.sampled_from(["panda", "z1", "so101"]),
    seed=st.integers(0, 2**31 - 1),
    reach=st.floats(0.0, 3.0),
    w_o=st.sampled_from([0.0, 0.1, 1.0]),
    mode=st.sampled_from(["speed", "distance"]),
)
def test_solutions_always_lie_within_limits(name, seed, reach, w_o, mode):
    """Any target (reachable or not), any seed within limits: the result is within limits."""
    model, solver = ROBOTS[name], SOLVERS[name]
    rng = np.random.default_rng(seed)
    pose = model.fk(model.random_values(rng))
    target = pin.SE3(pose.rotation, pose.translation * (1 + reach))
    opts = SolveOptions(timeout_ms=1.0, orientation_weight=w_o, mode=mode, rng_seed=seed)
    res = solver.solve(target, seed=model.random_values(rng), options=opts)
    assert model.within_limits(res.values, tol=0.0)
    if res.success:
        pe, re = world_residual(model, res.values, target)
        assert pe <= 1e-5 and (w_o == 0 or re <= 1e-5)


def test_unreachable_target_gives_no_solution_with_best_approximation():
    model, solver = ROBOTS["panda"], SOLVERS["panda"]
    start = model.mid_values()
    pose = model.fk(start)
    far = pin.SE3(pose.rotation, np.array([2.0, 0.0, 0.5]))
    res = solver.solve(far, options=SolveOptions(max_restarts=5, timeout_ms=60_000.0))
    assert res.status is Status.NO_SOLUTION and not res.success
    assert res.restarts == 5
    assert model.within_limits(res.values)
    seed_err, _ = world_residual(model, start, far)
    assert res.position_residual < seed_err
    # the arm stretches towards the target: ~0.85 m reach from the shoulder at z = 0.333
    assert res.position_residual == pytest.approx(world_residual(model, res.values, far)[0])
    assert res.position_residual < 1.3


def test_time_budget_gives_timed_out():
    _model, solver = ROBOTS["panda"], SOLVERS["panda"]
    far = pin.SE3(np.eye(3), np.array([5.0, 0.0, 0.0]))
    res = solver.solve(far, options=SolveOptions(timeout_ms=2.0))
    assert res.status is Status.TIMED_OUT
    assert res.elapsed_s < 0.5  # the budget ends the search (generous for a loaded machine)
    assert res.restarts >= 1


def test_position_only_ignores_orientation():
    model, solver = ROBOTS["so101"], SOLVERS["so101"]
    rng = np.random.default_rng(9)
    for i in range(10):
        pose = model.fk(model.random_values(rng))
        twisted = pin.SE3(pin.exp3(rng.normal(size=3)) @ pose.rotation, pose.translation)
        res = solver.solve(
            twisted, options=SolveOptions(orientation_weight=0.0, **{**BY_COUNT, "rng_seed": i})
        )
        assert res.success
        assert world_residual(model, res.values, twisted)[0] <= 1e-5


def test_distance_mode_returns_a_solution_nearer_the_seed():
    model, solver = ROBOTS["ur5"], SOLVERS["ur5"]
    rng = np.random.default_rng(4)
    nearer = 0
    for i in range(8):
        target = model.fk(model.random_values(rng))
        seed = model.random_values(rng)
        fast = solver.solve(
            target,
            seed=seed,
            options=SolveOptions(rng_seed=i, max_restarts=20, timeout_ms=60_000.0),
        )
        near = solver.solve(
            target,
            seed=seed,
            options=SolveOptions(rng_seed=i, max_restarts=20, timeout_ms=60_000.0, mode="distance"),
        )
        assert near.success and fast.success
        d_fast = np.linalg.norm(fast.values - seed)
        d_near = np.linalg.norm(near.values - seed)
        assert d_near <= d_fast + 1e-9
        nearer += d_near < d_fast - 1e-6
        assert near.restarts > fast.restarts
    assert nearer >= 1


def test_full_turn_joints_come_back_nearest_the_seed():
    model, solver = ROBOTS["ur5"], SOLVERS["ur5"]
    rng = np.random.default_rng(8)
    for i in range(10):
        q = model.random_values(rng)
        res = solver.solve(model.fk(q), seed=q, options=SolveOptions(**{**BY_COUNT, "rng_seed": i}))
        assert res.success
        assert np.all(np.abs(res.values - q) <= math.pi + 1e-9)


def test_same_rng_seed_same_result():
    model, solver = ROBOTS["z1"], SOLVERS["z1"]
    rng = np.random.default_rng(6)
    for _ in range(5):
        target = model.fk(model.random_values(rng))
        a = solver.solve(target, options=GENEROUS)
        b = solver.solve(target, options=GENEROUS)
        assert np.array_equal(a.values, b.values) and a.iterations == b.iterations


def test_second_tip_moves_only_its_arm():
    model, solver = ROBOTS["baxter"], SOLVERS["baxter"]
    rng = np.random.default_rng(1)
    target = model.fk(model.random_values(rng), "right_gripper")
    seed = model.mid_values()
    res = solver.solve(target, seed=seed, tip="right_gripper", options=GENEROUS)
    assert res.success and res.tip == "right_gripper"
    left = [i for i, n in enumerate(model.joint_names) if n.startswith("left_")]
    assert np.array_equal(res.values[left], seed[left])


@pytest.mark.parametrize(
    "opts",
    [
        SolveOptions(error="body", **BY_COUNT),
        SolveOptions(step="joint", **BY_COUNT),
        SolveOptions(damping="fixed", rho=1e-3, **BY_COUNT),
        SolveOptions(alpha=0.5, error="body", step="joint", **BY_COUNT),
    ],
    ids=["body", "joint-step", "fixed-damping", "alpha"],
)
def test_every_option_combination_solves(opts):
    model, solver = ROBOTS["panda"], SOLVERS["panda"]
    rng = np.random.default_rng(12)
    for _ in range(5):
        target = model.fk(model.random_values(rng))
        res = solver.solve(target, options=opts)
        assert res.success, res
        pe, re = world_residual(model, res.values, target)
        assert pe <= 1e-5 and re <= 1e-5 and model.within_limits(res.values, tol=0.0)


@pytest.mark.parametrize("opts", [SolveOptions(rng_seed=0), SolveOptions(error="body", rng_seed=0)])
def test_continuous_and_prismatic_joints(opts):
    rng = np.random.default_rng(3)
    model, solver = MIXED_MODEL, MIXED_SOLVER
    solved = 0
    for _ in range(10):
        x = model.random_values(rng)
        x[[3, 5]] += rng.choice([-2 * np.pi, 2 * np.pi], 2)  # continuous joints beyond one turn
        target = model.fk(x)
        res = solver.solve(target, options=SolveOptions(**BY_COUNT, error=opts.error))
        solved += res.success
        assert model.within_limits(res.values, tol=0.0)
        if res.success:
            assert world_residual(model, res.values, target)[0] <= 1e-5
    assert solved == 10
    wheel = model_from_urdf("wheel", WHEEL, "rim")
    target = wheel.fk([2.5])
    res = IKSolver(wheel, database_size=0).solve(
        target, options=SolveOptions(orientation_weight=0, **BY_COUNT)
    )
    assert res.success and np.allclose(
        wheel.fk(res.values).translation, target.translation, atol=1e-5
    )


def test_planar_arm_position_only():
    model = model_from_urdf("planar", PLANAR, "tip")
    solver = IKSolver(model, database_size=1000)
    target = pin.SE3(np.eye(3), np.array([0.3, 0.2, 0.0]))
    res = solver.solve(target, options=SolveOptions(orientation_weight=0.0, **BY_COUNT))
    assert res.success and world_residual(model, res.values, target)[0] <= 1e-5


# -- bad input ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("position", "orientation", "words"),
    [
        ([0, 0, math.nan], [0, 0, 0, 1], "finite"),
        ([0, math.inf, 0], [0, 0, 0, 1], "finite"),
        ([0, 0, 0], [0, 0, 0, 0], "zero"),
        ([0, 0, 0], [0, 0, 0, 2], "unit length"),
        ([0, 0], [0, 0, 0, 1], "3 values"),
        ([0, 0, 0], [0, 0, 1], "4 values"),
        ("abc", [0, 0, 0, 1], "lists of numbers"),
    ],
)
def test_bad_target_raises_invalid_target(position, orientation, words):
    with pytest.raises(InvalidTarget, match=words):
        make_pose(position, orientation)


def test_pose_round_trip():
    pose = make_pose([0.1, 0.2, 0.3], [0, 0, math.sin(0.2), math.cos(0.2)])
    p, q = pose_to_lists(pose)
    assert np.allclose(p, [0.1, 0.2, 0.3]) and np.allclose(q, [0, 0, math.sin(0.2), math.cos(0.2)])


def test_bad_seed_and_tip():
    model, solver = ROBOTS["panda"], SOLVERS["panda"]
    target = model.fk(model.mid_values())
    with pytest.raises(InvalidSeed, match="7 joints"):
        solver.solve(target, seed=np.zeros(3))
    with pytest.raises(InvalidSeed, match="outside its limits"):
        solver.solve(target, seed=np.full(7, 3.0))
    with pytest.raises(InvalidSeed, match="not finite"):
        solver.solve(target, seed=np.full(7, math.nan))
    with pytest.raises(FrameNotFound, match="panda_hand"):
        solver.solve(target, tip="no_such_link")


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"timeout_ms": 0}, "timeout_ms"),
        ({"position_tolerance": -1}, "position_tolerance"),
        ({"position_weight": 0, "orientation_weight": 0}, "both be 0"),
        ({"alpha": 1.5}, "alpha"),
        ({"mode": "fast"}, "mode must be one of"),
        ({"max_iterations": 0}, "max_iterations"),
        ({"rotation_tolerance": math.nan}, "rotation_tolerance"),
    ],
)
def test_bad_options_raise_invalid_options(kwargs, words):
    with pytest.raises(InvalidOptions, match=words):
        SolveOptions(**kwargs)
