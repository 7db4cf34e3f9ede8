"""The pure differential-IK tick: linearisation, DLS step, limits, integration, halt."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ik_service.diffik import DiffIK, SessionParams, _kernels
from ik_service.diffik.tick import warmup
from ik_service.models import load_preset, model_from_urdf
from ik_service.solver.pose_error import linearize_world

CONTINUOUS_URDF = """<?xml version="1.0"?>
<robot name="wrist">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="tool"/>
  <joint name="j1" type="continuous"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>
    <limit effort="1" velocity="2.0"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0 0 0.3"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="1" velocity="1.5"/></joint>
  <joint name="j3" type="prismatic"><parent link="l2"/><child link="tool"/>
    <origin xyz="0.2 0 0"/><axis xyz="1 0 0"/>
    <limit lower="0" upper="0.2" effort="1" velocity="0.3"/></joint>
</robot>
"""


@pytest.fixture(scope="module")
def panda():
    warmup()
    return load_preset("panda")


@pytest.fixture(scope="module")
def wrist():
    return model_from_urdf("wrist", CONTINUOUS_URDF, "tool")


def offset(pose: pin.SE3, dp, axis=(0.0, 0.0, 1.0), angle=0.0) -> pin.SE3:
    R = pin.AngleAxis(angle, np.asarray(axis, float) / np.linalg.norm(axis)).toRotationMatrix()
    return pin.SE3(R @ pose.rotation, pose.translation + np.asarray(dp, float))


def braking(d, a, dt):
    """Numpy twin of the kernel's braking rate: the largest v with v dt + v^2 / (2 a) <= d."""
    return np.where(d > 0, a * (np.sqrt(dt * dt + 2 * np.maximum(d, 0) / a) - dt), 0.0)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    rho=st.floats(0.0, 1e-1),
    dt=st.floats(1e-3, 2e-2),
    vscale=st.floats(0.05, 1.0),
    amax_scale=st.sampled_from([1.0, 30.0, 1e4]),
)
def test_kernel_matches_numpy_formula(seed, rho, dt, vscale, amax_scale):
    rng = np.random.default_rng(seed)
    n = 7
    J = rng.normal(size=(6, n))
    V = rng.normal(size=6) * 3
    vmax = rng.uniform(0.5, 3.0, n) * vscale
    amax = rng.uniform(0.5, 2.0, n) * amax_scale
    lo, hi = -rng.uniform(0.5, 2, n), rng.uniform(0.5, 2, n)
    q = rng.uniform(lo, hi)
    prev = rng.uniform(-vmax, vmax)
    dq = prev.copy()
    scale, _clamped, _accel = _kernels.dls_step(J, V, rho, 1 / vmax, amax, lo, hi, q, dt, dq)
    expect = J.T @ np.linalg.solve(J @ J.T + max(rho, 1e-12) * np.eye(6), V)
    ratio = np.max(np.abs(expect) / vmax)
    if ratio > 1:
        expect = expect / ratio
    assert scale == pytest.approx(min(1.0, 1 / ratio), rel=1e-9)
    change = expect - prev
    r = np.max(np.abs(change) / (amax * dt))
    if r > 1:
        expect = prev + change / r
    expect = np.clip(expect, -braking(q - lo, amax, dt), braking(hi - q, amax, dt))
    np.testing.assert_allclose(dq, expect, rtol=1e-7, atol=1e-9)


def test_braking_rate_never_needs_more_than_amax():
    """Following the braking bound toward a limit decelerates at most at amax and never crosses."""
    for a, dt, d0 in [(10.0, 0.002, 0.5), (1.0, 0.02, 0.01), (50.0, 0.001, 2.0)]:
        q, v, prev = 0.0, 0.0, 0.0
        for _ in range(100_000):
            v = min(_kernels.braking_rate(d0 - q, a, dt), prev + a * dt)
            assert prev - v <= a * dt * (1 + 1e-9) + 1e-15
            q += v * dt
            assert q <= d0 + 1e-12
            prev = v
            if v == 0.0:
                break
        assert d0 - q < 1e-6


@pytest.mark.parametrize("solver", ["dls", "qp"])
def test_error_decays_at_tau(panda, solver):
    """Static target, no limit active: e(t) ~ e0 exp(-t / tau); below 1 % after 5 tau."""
    tau = 0.1
    params = SessionParams(
        rate_hz=500, tau_position=tau, tau_orientation=tau, damping=1e-6, solver=solver
    )
    q0 = panda.mid_values()
    q0[3] = -1.6
    core = DiffIK(panda, params, q0)
    # small enough that even the first step, from rest, is within the acceleration limits
    target = offset(panda.fk(q0), [0.0002, -0.00013, 0.00013], axis=(1, 1, 0), angle=0.0006)
    e0 = np.linalg.norm(core.error(target)[1])
    dt = params.dt
    steps_per_tau = round(tau / dt)
    for k in range(1, 5 * steps_per_tau + 1):
        info = core.track(target, None, dt)
        assert info.scale == 1.0 and info.clamped == 0, "a limit became active"
        assert info.accel_limited == 0, "an acceleration limit became active"
        if k == steps_per_tau:
            ratio = np.linalg.norm(core.error(target)[1]) / e0
            assert ratio == pytest.approx(math.exp(-1), abs=0.02)
    ratio = np.linalg.norm(core.error(target)[1]) / e0
    assert ratio < 0.01
    assert ratio > 0.001  # exponential decay, not a jump


def test_far_target_approached_at_velocity_limits(panda):
    params = SessionParams(rate_hz=500, tau_position=0.02, tau_orientation=0.02, velocity_scale=0.5)
    q0 = panda.mid_values()
    q0[3] = -1.6
    core = DiffIK(panda, params, q0)
    target = offset(panda.fk(q0), [0.3, 0.2, -0.2], axis=(0, 0, 1), angle=1.0)
    vmax = panda.velocity * 0.5
    saturated = ramping = 0
    for _ in range(300):  # the first ~0.2 s ramp up at the acceleration limits
        q_before = core.q.copy()
        unconstrained = None
        info = core.track(target, None, params.dt)
        assert np.all(np.abs(core.dq) <= vmax * (1 + 1e-9))
        assert np.all(np.abs(core.q - q_before) <= params.dt * vmax * (1 + 1e-9))
        ramping += info.accel_limited > 0
        if info.scale < 1.0 and info.clamped == 0 and info.accel_limited == 0:
            saturated += 1
            assert np.max(np.abs(core.dq) / vmax) == pytest.approx(1.0)
        del unconstrained
    assert saturated >= 150 and 0 < ramping <= 0.25 / params.dt


def test_velocity_scaling_keeps_direction(panda):
    params = SessionParams(rate_hz=500, tau_position=0.01, tau_orientation=0.01, limit_margin=0.0)
    q0 = panda.mid_values()
    q0[3] = -1.6
    target = offset(panda.fk(q0), [0.2, 0.0, 0.0])
    core = DiffIK(panda, params, q0)
    _, e, J = linearize_world(panda, core.q, core.frame_id, target, exact=core.exact)
    V = core.gain * e
    free = J.T @ np.linalg.solve(J @ J.T + params.damping * np.eye(6), V)
    info = core.track(target, None, params.dt)
    assert info.scale < 1.0
    cos = free @ core.dq / (np.linalg.norm(free) * np.linalg.norm(core.dq))
    assert cos == pytest.approx(1.0, abs=1e-12)


def test_feed_forward_twist_moves_without_error(panda):
    params = SessionParams(rate_hz=500, damping=1e-8)
    q0 = panda.mid_values()
    q0[3] = -1.6
    core = DiffIK(panda, params, q0)
    p0 = panda.fk(q0)
    twist = np.array([0.05, 0, 0, 0, 0, 0])
    # already moving with the twist: no acceleration in this tick
    _, _, J = linearize_world(panda, core.q, core.frame_id, p0)
    core.dq[:] = J.T @ np.linalg.solve(J @ J.T + params.damping * np.eye(6), twist)
    info = core.track(p0, twist, params.dt)
    assert info.accel_limited == 0
    assert np.linalg.norm(info.e) < 1e-12
    moved = panda.fk(core.q).translation - p0.translation
    np.testing.assert_allclose(moved, twist[:3] * params.dt, atol=2e-6)


@st.composite
def scenario(draw):
    seed = draw(st.integers(0, 2**31))
    return {
        "seed": seed,
        "rate": draw(st.sampled_from([50.0, 200.0, 500.0, 1000.0])),
        "tau": draw(st.floats(0.005, 1.0)),
        "scale": draw(st.floats(0.05, 1.0)),
        "margin": draw(st.floats(0.0, 0.2)),
        "damping": draw(st.floats(0.0, 0.1)),
        "steps": draw(st.integers(1, 60)),
    }


def _check_limits(robot, sc, solver):
    rng = np.random.default_rng(sc["seed"])
    params = SessionParams(
        rate_hz=sc["rate"],
        tau_position=sc["tau"],
        tau_orientation=sc["tau"],
        velocity_scale=sc["scale"],
        limit_margin=sc["margin"],
        damping=sc["damping"],
        solver=solver,
    )
    core = DiffIK(robot, params, robot.random_values(rng))
    lo, hi = core.lo, core.hi
    vmax = robot.velocity * sc["scale"]
    inside = (core.q >= lo) & (core.q <= hi)
    for _ in range(sc["steps"]):
        target = robot.fk(robot.random_values(rng))  # far, jumping targets: the worst case
        twist = rng.normal(size=6) if rng.random() < 0.3 else None
        q_prev = core.q.copy()
        core.track(target, twist, params.dt)
        assert np.all(np.abs(core.dq) <= vmax * (1 + 1e-9) + 1e-12)
        step = core.q - q_prev
        wrap = np.array([j.type == "continuous" for j in robot.joints])
        step[wrap] = (step[wrap] + math.pi) % (2 * math.pi) - math.pi
        assert np.all(np.abs(step) <= params.dt * vmax * (1 + 1e-9) + 1e-12)
        assert robot.within_limits(core.q, tol=0.0)
        now_inside = (core.q >= lo) & (core.q <= hi)
        assert np.all(now_inside[inside]), "a joint left the margin band"
        inside = now_inside
        # a joint outside the band never moves further out
        assert np.all((core.q >= q_prev) | (core.q >= lo) | wrap)
        assert np.all((core.q <= q_prev) | (core.q <= hi) | wrap)


@settings(
    max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(sc=scenario())
def test_dls_never_exceeds_limits(panda, wrist, sc):
    _check_limits(panda, sc, "dls")
    _check_limits(wrist, sc, "dls")


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(sc=scenario())
def test_qp_never_exceeds_limits(panda, sc):
    _check_limits(panda, sc, "qp")


def test_qp_reaches_target_inside_limits(panda):
    params = SessionParams(rate_hz=200, tau_position=0.05, tau_orientation=0.05, solver="qp")
    q0 = panda.mid_values()
    q0[3] = -1.6
    goal = q0 + np.array([0.3, -0.2, 0.2, 0.3, -0.2, 0.3, 0.1])
    core = DiffIK(panda, params, q0)
    target = panda.fk(goal)
    for _ in range(600):
        core.track(target, None, params.dt)
    assert np.linalg.norm(core.error(target)[1]) < 1e-5


def test_halt_is_a_bounded_ramp(panda):
    params = SessionParams(rate_hz=500, tau_position=0.01, halt_time=0.2, limit_margin=0.0)
    q0 = panda.mid_values()
    q0[3] = -1.6
    core = DiffIK(panda, params, q0)
    target = offset(panda.fk(q0), [0.3, 0.0, 0.0])
    for _ in range(150):  # up to speed (the acceleration limits ramp it in about halt_time)
        core.track(target, None, params.dt)
    assert np.max(np.abs(core.dq) / core.vmax) > 0.9
    speeds = [core.dq.copy()]
    ticks = 0
    while not core.halt(params.dt):
        speeds.append(core.dq.copy())
        ticks += 1
        assert ticks < 1000
    assert np.all(core.dq == 0)
    assert (ticks + 1) * params.dt <= params.halt_time + 2 * params.dt
    decel = np.abs(np.diff(np.array([*speeds, core.dq]), axis=0)) / params.dt
    assert np.all(decel <= core.amax * (1 + 1e-6) + 1e-9)
    d0 = speeds[0] / np.linalg.norm(speeds[0])
    for v in speeds[1:]:
        assert v / np.linalg.norm(v) == pytest.approx(d0)


def test_continuous_joint_wraps(wrist):
    params = SessionParams(rate_hz=100)
    core = DiffIK(wrist, params, np.array([math.pi - 0.01, 0.5, 0.1]))
    core.dq[:] = [2.0, 0.0, 0.0]
    from ik_service.diffik import _kernels as k

    k.integrate(core.q, core.dq, 0.01, core.lo, core.hi, core._wrap)
    assert -math.pi < core.q[0] < -math.pi + 0.02
    q = wrist.to_q(np.array([math.pi - 0.01, 0.5, 0.1]))
    expect = wrist.to_values(pin.integrate(wrist.model, q, np.array([0.02, 0, 0])))
    np.testing.assert_allclose(core.q, expect, atol=1e-12)


def test_initial_values_inside_margin_band_stay_legal(panda):
    params = SessionParams(limit_margin=0.1, rate_hz=500, tau_position=0.01)
    q0 = panda.mid_values()
    q0[0] = panda.upper[0] - 0.01  # inside the margin band
    core = DiffIK(panda, params, q0)
    target = panda.fk(np.where(np.arange(7) == 0, panda.upper, q0))
    for _ in range(50):
        core.track(target, None, params.dt)
        assert core.q[0] <= q0[0] + 1e-12


def test_compiled_linearization_matches_pinocchio():
    """The compiled tick's error and Jacobian equal Pinocchio's, on chains with off-chain joints."""
    rng = np.random.default_rng(3)
    wrist = model_from_urdf("wrist", CONTINUOUS_URDF, "tool")
    for robot in (load_preset("panda"), load_preset("baxter"), load_preset("ur5"), wrist):
        for tip in robot.tips:
            for exact in (True, False):
                core = DiffIK(
                    robot, SessionParams(tip=tip, exact_jacobian=exact), robot.mid_values()
                )
                for _ in range(5):
                    core.q[:] = robot.random_values(rng)
                    target = robot.fk(robot.random_values(rng), tip)
                    info = core.evaluate(target)
                    ref = linearize_world(robot, core.q, core.frame_id, target, exact=exact)
                    np.testing.assert_allclose(info.e, ref.e, atol=1e-10)
                    np.testing.assert_allclose(info.J, ref.J, atol=1e-10)
                    np.testing.assert_allclose(info.R, ref.pose.rotation, atol=1e-12)
                    np.testing.assert_allclose(info.p, ref.pose.translation, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(
    pos=st.lists(st.floats(-10, 10), min_size=3, max_size=3),
    quat=st.lists(st.floats(-1, 1), min_size=4, max_size=4),
)
def test_parse_pose_matches_pinocchio_quaternions(pos, quat):
    import pinocchio as pin

    from ik_service.errors import InvalidTarget
    from ik_service.solver.types import parse_pose

    norm = float(np.linalg.norm(quat))
    if norm < 1e-9 or abs(norm - 1.0) > 1e-3:
        with pytest.raises(InvalidTarget, match="quaternion"):
            parse_pose(pos, quat)
        return
    R, p = parse_pose(pos, quat)
    x, y, z, w = quat
    expect = pin.Quaternion(w, x, y, z).normalized().toRotationMatrix()
    np.testing.assert_allclose(R, expect, atol=1e-12)
    np.testing.assert_allclose(p, pos, atol=0)


def test_target_with_twist_is_advanced_by_its_age(panda):
    params = SessionParams(rate_hz=500, damping=1e-8)
    q0 = panda.mid_values()
    q0[3] = -1.6
    core = DiffIK(panda, params, q0)
    p0 = panda.fk(q0)
    twist = np.array([0.05, -0.02, 0.0, 0.0, 0.0, 0.3])
    info = core.track(p0, twist, params.dt, advance=0.02)
    np.testing.assert_allclose(info.e[:3], 0.02 * twist[:3], atol=1e-12)
    np.testing.assert_allclose(info.e[3:], 0.02 * twist[3:], atol=1e-9)
    core2 = DiffIK(panda, params, q0)
    info = core2.track(p0, None, params.dt, advance=0.02)  # no twist: nothing to advance
    assert np.linalg.norm(info.e) < 1e-12


def test_qp_step_matches_qpsolvers(panda):
    from qpsolvers import solve_qp

    rng = np.random.default_rng(5)
    params = SessionParams(rate_hz=200, tau_position=0.02, solver="qp", velocity_scale=0.3)
    for _ in range(20):
        core = DiffIK(panda, params, panda.random_values(rng))
        core.dq[:] = rng.uniform(-core.vmax, core.vmax)  # moving: the acceleration bounds matter
        target = panda.fk(panda.random_values(rng))
        q_before, dq_before, dt = core.q.copy(), core.dq.copy(), params.dt
        _, e, J = linearize_world(panda, core.q, core.frame_id, target, exact=core.exact)
        V = core.gain * e
        pl = np.maximum(-core.vmax, -braking(q_before - core.lo, core.amax, dt))
        pu = np.minimum(core.vmax, braking(core.hi - q_before, core.amax, dt))
        al, au = dq_before - core.amax * dt, dq_before + core.amax * dt
        lb, ub = np.maximum(pl, al), np.minimum(pu, au)
        conflict = lb > ub  # braking wins over the acceleration limit
        lb = np.where(conflict, np.where(al > pu, pu, pl), lb)
        ub = np.where(conflict, lb, ub)
        P = J.T @ J + params.damping * np.eye(7)
        expect = solve_qp(P, -(J.T @ V), lb=lb, ub=ub, solver="proxqp")
        core.track(target, None, params.dt)
        np.testing.assert_allclose(core.dq, expect, atol=1e-5)
