import numpy as np
import pinocchio as pin
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from ik_service.models import load_preset, model_from_urdf
from ik_service.numerics.chain import linearize, workspace
from ik_service.numerics.lie import log3
from ik_service.solver.pose_error import (
    body_error,
    linearize_body,
    linearize_world,
    world_error,
)
from ik_service.solver.reference import dls_step_joint, dls_step_task

from .urdfs import MIXED

MODELS = {
    "panda": load_preset("panda"),
    "ur5": load_preset("ur5"),
    "mixed": model_from_urdf("mixed", MIXED, "tool"),
}


def _fd_jacobian(model, x, target, err, h=1e-6):
    J = np.zeros((6, model.n))
    for i in range(model.n):
        dx = np.zeros(model.n)
        dx[i] = h
        J[:, i] = -(err(model.fk(x + dx), target) - err(model.fk(x - dx), target)) / (2 * h)
    return J


def _inside(model, rng):
    x = model.random_values(rng)
    lo = np.where(np.isfinite(model.lower), model.lower, -3)
    hi = np.where(np.isfinite(model.upper), model.upper, 3)
    return np.clip(x, lo + 1e-3, hi - 1e-3)


@settings(max_examples=25, deadline=None)
@given(name=st.sampled_from(sorted(MODELS)), seed=st.integers(0, 2**32 - 1))
def test_world_jacobian_matches_finite_differences(name, seed):
    model = MODELS[name]
    rng = np.random.default_rng(seed)
    x, target = _inside(model, rng), model.fk(_inside(model, rng))
    lin = linearize_world(model, x, model.frame_id(model.default_tip), target)
    assume(np.linalg.norm(lin.e[3:]) < 3.0)
    assert np.allclose(lin.e, world_error(model.fk(x), target))
    assert np.abs(lin.J - _fd_jacobian(model, x, target, world_error)).max() < 1e-5


@settings(max_examples=25, deadline=None)
@given(name=st.sampled_from(sorted(MODELS)), seed=st.integers(0, 2**32 - 1))
def test_body_jacobian_matches_finite_differences(name, seed):
    model = MODELS[name]
    rng = np.random.default_rng(seed)
    x, target = _inside(model, rng), model.fk(_inside(model, rng))
    lin = linearize_body(model, x, model.frame_id(model.default_tip), target)
    # Log is not smooth at a half turn: finite differences are meaningless there.
    assume(np.linalg.norm(lin.e[3:]) < 3.0)
    assert np.allclose(lin.e, body_error(model.fk(x), target))
    assert np.abs(lin.J - _fd_jacobian(model, x, target, body_error)).max() < 1e-5


def test_error_order_is_position_first_desired_minus_current():
    model = MODELS["panda"]
    x = model.mid_values()
    pose = model.fk(x)
    target = pin.SE3(pose.rotation, pose.translation + np.array([0.1, 0, 0]))
    e = world_error(pose, target)
    assert np.allclose(e, [0.1, 0, 0, 0, 0, 0])
    rot = pin.SE3(pin.exp3(np.array([0, 0, 0.2])) @ pose.rotation, pose.translation)
    assert np.allclose(world_error(pose, rot), [0, 0, 0, 0, 0, 0.2])


@settings(max_examples=25, deadline=None)
@given(
    name=st.sampled_from(sorted(MODELS)),
    seed=st.integers(0, 2**32 - 1),
    w_o=st.sampled_from([0.0, 0.3, 1.0]),
)
def test_kernel_linearization_equals_pinocchio(name, seed, w_o):
    model = MODELS[name]
    rng = np.random.default_rng(seed)
    x, target = _inside(model, rng), model.fk(_inside(model, rng))
    lin = linearize_world(model, x, model.frame_id(model.default_tip), target)
    c = model.chain()
    # NaN-filled outputs: every entry must be written (a prismatic column's rotation rows too)
    e, J = np.full(6, np.nan), np.full((6, model.n), np.nan)
    sw = np.sqrt([1.0, w_o])
    _E, pe, re = linearize(
        c.placement,
        c.axis,
        c.kind,
        c.tip_placement,
        x[c.index],
        np.arange(c.index.size),
        np.ascontiguousarray(target.translation),
        np.ascontiguousarray(target.rotation),
        sw,
        True,
        e,
        J,
        np.empty((3, 3)),
        np.empty(3),
        workspace(c.index.size),
    )
    W = np.repeat(sw, 3)
    assert np.allclose(e, W * lin.e, atol=1e-12)
    assert np.allclose(J, W[:, None] * lin.J[:, c.index], atol=1e-10)
    assert pe == pytest.approx(np.linalg.norm(lin.e[:3]))
    assert re == pytest.approx(np.linalg.norm(lin.e[3:]))


def test_log3_near_pi_is_robust():
    out = np.empty(3)
    for axis in (np.array([1.0, 0, 0]), np.array([0, 0.6, 0.8]), np.array([-0.48, 0.6, 0.64])):
        for angle in (np.pi - 1e-7, np.pi - 1e-5, np.pi - 0.5, 1e-8, 0.3):
            w = axis / np.linalg.norm(axis) * angle
            theta = log3(pin.exp3(w), out)
            assert theta == pytest.approx(angle, abs=1e-6)
            assert np.allclose(pin.exp3(out), pin.exp3(w), atol=1e-6)


@settings(max_examples=50, deadline=None)
@given(
    m=st.integers(3, 6),
    n=st.integers(1, 9),
    rho=st.floats(1e-6, 10.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_task_and_joint_space_dls_steps_agree(m, n, rho, seed):
    rng = np.random.default_rng(seed)
    J, e = rng.normal(size=(m, n)), rng.normal(size=m)
    a, b = dls_step_task(J, e, rho), dls_step_joint(J, e, rho)
    assert np.allclose(a, b, rtol=1e-6, atol=1e-9 * (1 + np.abs(b).max()))
