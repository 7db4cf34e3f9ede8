"""Collision models: scenes (checked, bounded), robot geometry and pairs, distances, clear solves.

Real Pinocchio models and coal geometry (the URDF's meshes as convex hulls); no mocks.
"""

from __future__ import annotations

import math

import coal
import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ik_service.collision import (
    CollisionChecker,
    Scene,
    for_preset,
    from_urdf_text,
    obstacle_of,
)
from ik_service.collision.geometry import primitive_collisions
from ik_service.collision.scene import MAX_OBSTACLES, MAX_SIZE
from ik_service.collision.solve import solve_clear
from ik_service.errors import InvalidOptions, TooLarge
from ik_service.models import load_preset, model_from_urdf
from ik_service.solver import IKSolver, SolveOptions
from ik_service.solver.types import Status


def box(name: str, pos, size=(0.1, 0.1, 0.1)) -> dict:  # type: ignore[no-untyped-def]
    return {"name": name, "shape": "box", "size": list(size),
            "pose": {"position": list(pos), "orientation": [0, 0, 0, 1]}}  # fmt: skip


@pytest.fixture(scope="module")
def panda():  # type: ignore[no-untyped-def]
    robot = load_preset("panda")
    return robot, for_preset(robot)


# -- scenes ------------------------------------------------------------------------------------


def test_scene_add_replace_remove_clear() -> None:
    s = Scene().add([obstacle_of(box("a", (1, 0, 0))), obstacle_of(box("b", (0, 1, 0)))])
    assert s.names() == ["a", "b"] and s.version == 1
    s2 = s.add([obstacle_of(box("a", (2, 0, 0)))])  # same name: replaced
    assert s2.names() == ["b", "a"] and s2.obstacles[1].position == (2.0, 0.0, 0.0)
    with pytest.raises(InvalidOptions, match="no obstacles named"):
        s2.remove(["zzz"])
    assert s2.remove(["a"]).names() == ["b"]
    assert s2.clear().obstacles == () and s2.clear().version == s2.version + 1
    back = Scene.from_wire(s2.to_wire(), s2.version)
    assert back == s2


def test_scene_bounds() -> None:
    many = [obstacle_of(box(f"o{i}", (i, 0, 0))) for i in range(MAX_OBSTACLES + 1)]
    with pytest.raises(TooLarge):
        Scene().add(many)
    with pytest.raises(InvalidOptions, match="unique"):
        Scene().add([many[0], many[0]])
    with pytest.raises(InvalidOptions, match="takes 1 size"):
        obstacle_of({"name": "s", "shape": "sphere", "size": [1, 2], "pose": {}})
    with pytest.raises(InvalidOptions, match="shape"):
        obstacle_of({"name": "s", "shape": "torus", "size": [1], "pose": {}})
    with pytest.raises(InvalidOptions, match="position"):
        obstacle_of(box("far", (1e4, 0, 0)))
    with pytest.raises(InvalidOptions, match="quaternion"):
        obstacle_of({**box("q", (0, 0, 0)), "pose": {"position": [0, 0, 0],
                                                     "orientation": [0, 0, 0, 0]}})  # fmt: skip
    plane = obstacle_of({"name": "floor", "shape": "plane", "size": [], "pose": {}})
    assert plane.size == () and plane.orientation == (0.0, 0.0, 0.0, 1.0)


@settings(max_examples=60, deadline=None)
@given(
    shape=st.sampled_from(["box", "sphere", "cylinder", "capsule", "plane"]),
    size=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=0, max_size=4),
    pos=st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=3, max_size=3),
)
def test_any_obstacle_is_checked_or_refused(shape, size, pos) -> None:  # type: ignore[no-untyped-def]
    data = {"name": "x", "shape": shape, "size": size,
            "pose": {"position": pos, "orientation": [0, 0, 0, 1]}}  # fmt: skip
    try:
        o = obstacle_of(data)
    except InvalidOptions:
        return
    assert all(math.isfinite(v) and 0 < v <= MAX_SIZE for v in o.size)
    assert all(math.isfinite(v) and abs(v) <= 1000 for v in o.position)


# -- geometry and distances --------------------------------------------------------------------


def test_preset_pairs_follow_the_srdf_or_adjacent_links(panda) -> None:  # type: ignore[no-untyped-def]
    _, geom = panda
    assert geom.pairs_source == "srdf:panda.srdf"
    names = {tuple(sorted(p)) for p in _pair_names(geom.geometry)}
    assert ("panda_link0_0", "panda_link1_0") not in names  # disabled by the SRDF (adjacent)
    assert ("panda_link1_0", "panda_link3_0") not in names  # never collide (SRDF)
    assert ("panda_link1_0", "panda_link7_0") in names
    so = for_preset(load_preset("so100"))
    assert so.pairs_source == "adjacent links"
    assert ("shoulder_0", "upper_arm_0") not in {tuple(sorted(p)) for p in _pair_names(so.geometry)}
    for g in geom.geometry.geometryObjects:  # hulls or primitives, never meshes
        assert not isinstance(g.geometry, coal.BVHModelBase), g.name


def _pair_names(geometry: pin.GeometryModel) -> list[tuple[str, str]]:
    objs = geometry.geometryObjects
    return [(objs[c.first].name, objs[c.second].name) for c in geometry.collisionPairs]


def test_scene_pairs_and_distance_gradient(panda) -> None:  # type: ignore[no-untyped-def]
    robot, geom = panda
    q = robot.mid_values()
    q[3] = -1.6
    hand = robot.fk(q).translation
    scene = Scene.from_wire([box("b", hand + np.array([0.0, 0.0, -0.15]))])
    c = CollisionChecker(geom, scene)
    assert c.n_pairs == geom.n_pairs + sum(geom.moving)  # the base is fixed: no pair
    prox = c.proximity(q)
    assert "scene:b" in prox.pair and 0 < prox.distance < 0.15
    close = next(p for p in c.close_pairs(q, 1.0) if p.pair == prox.pair)
    assert close.distance == pytest.approx(prox.distance)
    rng = np.random.default_rng(0)
    for _ in range(5):  # first order: d(q + h v) - d(q) ~ h g.v
        v = rng.normal(size=robot.n)
        v /= np.linalg.norm(v)
        h = 1e-3
        moved = next(p for p in c.close_pairs(q + h * v, 1.0) if p.pair == prox.pair)
        assert (moved.distance - close.distance) == pytest.approx(h * close.gradient @ v, abs=2e-5)


def test_registered_model_uses_primitive_collisions_only() -> None:
    urdf = (
        '<robot name="t"><link name="base"><collision><geometry><box size="0.2 0.2 0.1"/>'
        "</geometry></collision></link>"
        '<link name="l1"><collision><origin xyz="0.25 0 0"/><geometry><cylinder radius="0.03" '
        'length="0.5"/></geometry></collision><collision><geometry><mesh filename="/etc/x.stl"/>'
        "</geometry></collision></link>"
        '<link name="l2"><collision><origin xyz="0.45 0 0"/><geometry><sphere radius="0.05"/>'
        '</geometry></collision></link><link name="tool"/>'
        '<joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>'
        '<axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="2"/></joint>'
        '<joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>'
        '<origin xyz="0.5 0 0"/><axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="1" '
        'velocity="2"/></joint>'
        '<joint name="jt" type="fixed"><parent link="l2"/><child link="tool"/>'
        '<origin xyz="0.3 0 0"/></joint></robot>'
    )
    assert primitive_collisions(urdf)[1] == 1
    robot = model_from_urdf("prim", urdf, "tool")
    geom = from_urdf_text(robot, urdf)
    assert geom.skipped == 1 and geom.geometry.ngeoms == 3
    assert geom.n_pairs == 1  # base-l2 only: base-l1 and l1-l2 are adjacent
    c = CollisionChecker(geom, Scene())
    assert c.proximity(np.array([0.0, 0.0])).distance > 0
    assert c.proximity(np.array([0.0, 3.0])).distance < 0.0  # l2 folded back onto the base


# -- collision-free solves ---------------------------------------------------------------------


@pytest.mark.parametrize("strategy", ["repair", "reject"])
def test_solutions_keep_the_margin_or_fail_naming_the_pair(panda, strategy) -> None:  # type: ignore[no-untyped-def]
    robot, geom = panda
    table = Scene.from_wire([box("table", (0, 0, -0.045), (1.6, 1.6, 0.05))])
    c = CollisionChecker(geom, table)
    solver = IKSolver(robot, database_size=2000)
    rng = np.random.default_rng(1)
    opts = SolveOptions(timeout_ms=60_000, max_restarts=300, rng_seed=0)
    solved = 0
    while solved < 5:
        q = robot.random_values(rng)
        if not c.clear_of(q, 0.02):
            continue
        T = robot.fk(q)
        out = solve_clear(solver, c, T, None, opts, None, 0.01, strategy)
        assert out.result.success
        assert c.proximity(out.result.values).distance >= 0.01
        assert out.proximity.distance >= 0.01
        pose = robot.fk(out.result.values)
        assert np.linalg.norm(pose.translation - T.translation) < 1e-4
        solved += 1
    below = pin.SE3(np.diag([1.0, -1.0, -1.0]), np.array([0.5, 0.0, -0.2]))  # under the table
    few = SolveOptions(timeout_ms=60_000, max_restarts=30, rng_seed=0, position_weight=1.0)
    out = solve_clear(solver, c, below, None, few, None, 0.01, strategy)
    assert out.result.status is not Status.SOLVED
