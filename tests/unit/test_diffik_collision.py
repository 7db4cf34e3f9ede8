"""Collision-aware sessions: a streamed figure eight whose path crosses a box (real geometry).

The panda's hand is sent along a figure eight in the y-z plane whose right lobe passes through a
small box. Every tick's published reference is checked with an independent checker (its own
``CollisionChecker`` on the same geometry and scene): in QP mode it keeps the margin on every
tick and goes on tracking (it slides along the box); in DLS mode it halts in front of the box,
also never within the margin.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ik_service.collision import CollisionChecker, Scene, for_preset
from ik_service.diffik import Session, SessionParams, State
from ik_service.diffik.collisions import CollisionGuard
from ik_service.models import load_preset
from ik_service.solver.types import pose_to_lists

from .streams import offer_target, wire_forms

MARGIN = 0.02
A = 0.15  # half-width of the eight [m]; the box sits on its right end
RATE = 100.0


class Clock:
    def __init__(self) -> None:
        self.ns = 1_000_000_000

    def __call__(self) -> int:
        return self.ns


@pytest.fixture(scope="module")
def setup():  # type: ignore[no-untyped-def]
    robot = load_preset("panda")
    geometry = for_preset(robot)
    q0 = robot.mid_values()
    q0[3] = -1.6
    home = robot.fk(q0)
    box = {"name": "box", "shape": "box", "size": [0.06, 0.06, 0.06],
           "pose": {"position": (home.translation + np.array([0.0, A, 0.0])).tolist(),
                    "orientation": [0, 0, 0, 1]}}  # fmt: skip
    return robot, geometry, Scene.from_wire([box]), q0, home


def run(setup, solver: str, seconds: float):  # type: ignore[no-untyped-def]
    robot, geometry, scene, q0, home = setup
    clock = Clock()
    refs: list[dict] = []
    statuses: list[dict] = []
    params = SessionParams(rate_hz=RATE, solver=solver, avoid_collisions=True,
                           collision_margin=MARGIN, stale_timeout=1.0)  # fmt: skip
    s = Session("s1", "panda", robot, params, q0, **wire_forms(refs, statuses), clock=clock)
    s.core.collisions = CollisionGuard(CollisionChecker(geometry, scene), MARGIN)
    check = CollisionChecker(geometry, scene)  # the independent check
    p0, orient = pose_to_lists(home)
    w = 2 * math.pi / 4.0  # one eight in 4 s
    distances, tracking = [], 0
    for k in range(int(seconds * RATE)):
        t = k / RATE
        dp = [0.0, A * math.sin(w * t), 0.5 * A * math.sin(2 * w * t)]
        position = [a + b for a, b in zip(p0, dp, strict=True)]
        offer_target(s, {"seq": k + 1, "pose": {"position": position, "orientation": orient}})
        clock.ns += round(1e9 / RATE)
        s.tick()
        q = np.array(refs[-1]["position"])
        distances.append(check.proximity(q).distance)
        tracking += refs[-1]["state"] == "tracking"
    return s, refs, statuses, np.array(distances), tracking


def test_qp_reference_slides_along_the_box_keeping_the_margin(setup) -> None:  # type: ignore[no-untyped-def]
    s, refs, _, d, tracking = run(setup, "qp", 2.0)  # the right lobe and back
    assert d.min() >= MARGIN, f"reference came within {d.min():.4f} m"
    assert d.min() < MARGIN + 0.01, "the path never reached the box: the test proves nothing"
    assert tracking == len(refs)  # it slides, never halts
    assert s.core.qp_failures == 0
    status = s.status()
    assert status.min_distance is not None and status.min_distance >= MARGIN
    assert len(status.min_distance_pair) == 2
    assert s.count.faults == 0


def test_dls_halts_before_the_box(setup) -> None:  # type: ignore[no-untyped-def]
    s, _, statuses, d, _ = run(setup, "dls", 1.5)
    assert d.min() >= MARGIN, f"reference came within {d.min():.4f} m"
    reasons = [st["reason"] for st in statuses]
    assert "collision_halt" in reasons
    first = reasons.index("collision_halt")
    assert statuses[first]["state"] == State.HALTING.value
    assert s.count.faults >= 1
