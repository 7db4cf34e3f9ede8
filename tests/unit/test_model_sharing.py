"""One RobotModel shared by many threads: immutable, per-thread Pinocchio data, same answers.

The concurrency tests run their threads with a 10 us GIL switch interval, so that a thread is
preempted between two Pinocchio calls many times per run: a ``pin.Data`` shared between threads
then gives wrong poses here (checked by reintroducing one), where the default 5 ms interval would
almost never show it.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pinocchio as pin
import pytest

from ik_service.diffik import DiffIK, SessionParams
from ik_service.models import load_preset
from ik_service.solver.pose_error import linearize_body, linearize_world

THREADS = 8


@pytest.fixture(scope="module")
def panda():
    return load_preset("panda")


@pytest.fixture
def preemptive() -> Iterator[None]:
    """Switch threads every 10 us while the test runs."""
    before = sys.getswitchinterval()
    sys.setswitchinterval(1e-5)
    try:
        yield
    finally:
        sys.setswitchinterval(before)


def _in_threads(work: Callable[[int], Any], n: int = THREADS) -> list[Any]:
    """``work(k)`` for k in range(n), each on its own thread, started together; their results."""
    start = threading.Barrier(n, timeout=30)
    out: list[Any] = [None] * n
    errors: list[BaseException] = []

    def run(k: int) -> None:
        try:
            start.wait()
            out[k] = work(k)
        except BaseException as exc:
            errors.append(exc)
            start.abort()

    threads = [threading.Thread(target=run, args=(k,), daemon=True) for k in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not any(t.is_alive() for t in threads), "a thread did not finish in 60 s"
    assert not errors, errors[0]
    return out


def test_model_is_immutable(panda):
    with pytest.raises(dataclasses.FrozenInstanceError):
        panda.tips = ("panda_link8",)  # type: ignore[misc]
    arrays = [panda.lower, panda.upper, panda.velocity, panda.acceleration, panda.full_turn]
    for tip in panda.tips:
        c = panda.chain(tip)
        arrays += [c.placement, c.axis, c.kind, c.index, c.tip_placement, c.lower, c.upper, c.wrap]
    for a in arrays:
        with pytest.raises(ValueError, match="read-only"):
            a[...] = 0
    panda.frames.append("nose")  # a copy
    assert "nose" not in panda.frames
    own = panda.chain().copy()
    own.lower[0] = -9.0  # the copy is the caller's: writable, and the model keeps its own
    assert panda.chain().lower[0] == panda.lower[0] != -9.0


def test_each_thread_has_its_own_data(panda):
    mine = panda.thread_data()
    assert panda.thread_data() is mine
    others = _in_threads(lambda k: panda.thread_data(), 4)
    assert len({id(d) for d in [mine, *others]}) == 5
    assert all(isinstance(d, pin.Data) for d in others)


def test_concurrent_kinematics_equal_the_sequential(panda, preemptive):
    """FK and Jacobians from 8 threads at once equal, bit for bit, the same calls made alone."""
    rng = np.random.default_rng(11)
    tips = panda.tips
    calls = [
        (panda.random_values(rng), tips[i % len(tips)], panda.fk(panda.random_values(rng)))
        for i in range(400)
    ]

    def evaluate(values: np.ndarray, tip: str, target: pin.SE3) -> bytes:
        fid = panda.frame_id(tip)
        world = linearize_world(panda, values, fid, target)
        body = linearize_body(panda, values, fid, target)
        return b"".join(
            [
                panda.fk(values, tip).homogeneous.tobytes(),
                world.pose.homogeneous.tobytes(),
                world.e.tobytes(),
                world.J.tobytes(),
                body.e.tobytes(),
                body.J.tobytes(),
            ]
        )

    alone = [evaluate(*c) for c in calls]

    def work(k: int) -> list[int]:
        order = list(range(len(calls)))
        np.random.default_rng(k).shuffle(order)
        return [i for i in order if evaluate(*calls[i]) != alone[i]]

    wrong = _in_threads(work)
    assert sum(len(w) for w in wrong) == 0, f"wrong answers per thread: {[len(w) for w in wrong]}"


def test_chain_of_another_frame_is_built_once(preemptive):
    robot = load_preset("panda")  # a fresh model: no chain built yet for link5
    chains = _in_threads(lambda k: robot.chain("panda_link5"))
    assert all(c is chains[0] for c in chains)
    assert chains[0].index.tolist() == [0, 1, 2, 3, 4]


def test_sessions_share_the_model_and_tick_as_alone(panda, preemptive):
    """Differential-IK cores on one model, ticking in 8 threads, give the references they give
    ticking alone (their state is theirs; the model is only read)."""
    rng = np.random.default_rng(5)
    starts = [panda.random_values(rng) for _ in range(THREADS)]
    targets = [panda.fk(panda.random_values(rng)) for _ in range(THREADS)]
    params = SessionParams(rate_hz=500)

    def run(k: int) -> bytes:
        core = DiffIK(panda, params, starts[k])
        assert core.robot is panda
        poses = []
        for _ in range(150):
            core.track(targets[k], None, params.dt)
            poses.append(core.pose().homogeneous.tobytes())
        return core.q.tobytes() + core.dq.tobytes() + b"".join(poses)

    alone = [run(k) for k in range(THREADS)]
    assert _in_threads(run) == alone
