"""Collision-free IK: the plain solver's candidates, checked outside its compiled loop.

The plain solver (:class:`~ik_service.solver.IKSolver`) is not changed: this module drives it one
start at a time (``max_restarts=0``: one LM attempt from a given start) and checks each solution
with a :class:`~ik_service.collision.checker.CollisionChecker`. A solution is accepted when every
active pair (self and scene) is at least ``margin`` [m] apart.

Starts, in order: the seed, the seed database's neighbours of the target, then uniformly random
configurations (``rng_seed``), until a solution is accepted (``speed``) or the budget ends
(``distance``: the accepted solution nearest the seed), or ``max_restarts`` starts were used.

Two strategies for a solution that is too close:

- ``reject`` (default): the baseline (what MoveIt does with a validity callback): drop it, next
  start;
- ``repair``: first move it away from the obstacle in the null space of the tip's
  Jacobian, ``dq = s N g / |N g|`` with ``N = I - J^+ J`` and ``g`` the sum of the distance
  gradients of the pairs nearer than ``margin + REPAIR_BAND``, ``s`` = :data:`REPAIR_STEP` [rad],
  then re-solve from there (one LM attempt, which starts next to a solution and so converges in a
  few iterations) and check again, up to :data:`REPAIR_TRIES` times; a redundant arm usually
  keeps the pose and clears the obstacle (the elbow swings away); a non-redundant one falls back
  to the next start (a 6-DoF arm never tries). ``bench/collision_bench.py`` compares the two:
  on its table-and-shelf scene rejection measures as fast at the median and faster in the tail
  (``bench/RESULTS.md``), so it is the default.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Iterator
from typing import Literal, NamedTuple

import numpy as np
import pinocchio as pin

from ik_service.collision.checker import NO_PAIR, CollisionChecker, Proximity
from ik_service.solver import IKSolver, SolveOptions, SolveResult
from ik_service.solver.types import Status

Strategy = Literal["reject", "repair"]

REPAIR_TRIES = 3
"""Null-space repairs of one colliding solution before the next start."""
REPAIR_STEP = 0.25
"""Length of one null-space repair step [rad]."""
REPAIR_BAND = 0.03
"""Pairs nearer than ``margin + REPAIR_BAND`` [m] push a repair."""


class ClearResult(NamedTuple):
    """A collision-free solve's result and the closest pair of its values.

    Attributes:
        result: the solve result; ``SOLVED`` only if its values keep the margin.
        proximity: the closest active pair at ``result.values`` (when not solved: of the best
            candidate found, the pose solution with the largest distance; :data:`NO_PAIR` when
            no pose solution was found).
        candidates: pose solutions checked.
    """

    result: SolveResult
    proximity: Proximity
    candidates: int


def solve_clear(
    solver: IKSolver,
    checker: CollisionChecker,
    target: pin.SE3,
    seed: np.ndarray | None,
    options: SolveOptions,
    tip: str | None = None,
    margin: float = 0.0,
    strategy: Strategy = "reject",
) -> ClearResult:
    """Solve for ``target`` keeping ``margin`` [m] on every active pair (module docstring).

    Raises:
        FrameNotFound, InvalidSeed: as :meth:`IKSolver.solve`.
    """
    t0 = time.perf_counter()
    robot = solver.robot
    deadline = t0 + options.timeout_ms * 1e-3
    # the first solve checks the seed (InvalidSeed before any work)
    seed_values = solver._mid if seed is None else np.asarray(seed, dtype=float)
    one = _single(options)
    starts: Iterator[np.ndarray] | None = None  # after the seed, in the plain solver's order
    best: tuple[SolveResult, Proximity] | None = None
    accepted: tuple[SolveResult, Proximity] | None = None
    last: SolveResult | None = None
    iterations = attempts = candidates = 0
    timed_out = False
    while attempts <= options.max_restarts:
        if attempts > 0 and time.perf_counter() >= deadline:
            timed_out = True
            break
        if attempts == 0:
            start = seed_values
        else:
            if starts is None:  # made only when the seed is not enough
                rng = np.random.default_rng(options.rng_seed)
                every = solver._starts(solver._tip(tip), seed_values, rng, target)
                starts = itertools.islice(every, 1, None)
            start = next(starts)
        res = solver.solve(target, start, one, tip)
        attempts += 1
        iterations += res.iterations
        last = res
        tries = REPAIR_TRIES if strategy == "repair" and robot.n > 6 else 0
        prox = NO_PAIR
        while res.success:
            candidates += 1
            prox = checker.proximity(res.values)
            if best is None or prox.distance > best[1].distance:
                best = (res, prox)
            if prox.distance >= margin:
                break
            if tries == 0 or time.perf_counter() >= deadline:
                res = dataclasses.replace(res, status=Status.NO_SOLUTION)
                break
            tries -= 1
            pushed = _push(solver, checker, res.values, tip, margin)
            if pushed is None:
                res = dataclasses.replace(res, status=Status.NO_SOLUTION)
                break
            res = solver.solve(target, pushed, one, tip)
            iterations += res.iterations
        if res.success:
            if accepted is None or _nearer(res.values, accepted[0].values, seed_values):
                accepted = (res, prox)
            if options.mode == "speed":
                break
    elapsed = time.perf_counter() - t0
    restarts = max(attempts - 1, 0)
    if accepted is not None:
        res, prox = accepted  # a result of this call's own: its counts are the whole search's
        res.iterations, res.restarts, res.elapsed_s = iterations, restarts, elapsed
        return ClearResult(res, prox, candidates)
    if best is not None:
        res, prox = best
        status = Status.NO_SOLUTION
    else:
        assert last is not None
        res, prox = last, NO_PAIR
        status = Status.TIMED_OUT if timed_out else Status.NO_SOLUTION
    out = dataclasses.replace(
        res, status=status, iterations=iterations, restarts=restarts, elapsed_s=elapsed
    )
    return ClearResult(out, prox, candidates)


_SINGLE: dict[int, tuple[SolveOptions, SolveOptions]] = {}


def _single(options: SolveOptions) -> SolveOptions:
    """``options`` for one attempt from one start (cached by identity: options are frozen)."""
    held = _SINGLE.get(id(options))
    if held is not None and held[0] is options:
        return held[1]
    one = dataclasses.replace(
        options, max_restarts=0, mode="speed", first_start=0, record=False, rng_seed=None
    )
    if len(_SINGLE) > 256:
        _SINGLE.clear()
    _SINGLE[id(options)] = (options, one)  # the key object is kept alive: its id stays its own
    return one


def _nearer(a: np.ndarray, b: np.ndarray, seed: np.ndarray) -> bool:
    return float(np.sum((a - seed) ** 2)) < float(np.sum((b - seed) ** 2))


def _push(
    solver: IKSolver,
    checker: CollisionChecker,
    values: np.ndarray,
    tip: str | None,
    margin: float,
) -> np.ndarray | None:
    """One null-space step away from the pairs nearer than the margin band, within limits."""
    robot = solver.robot
    close = checker.close_pairs(values, margin + REPAIR_BAND)
    if not close:
        return None
    g = np.zeros(robot.n)
    for c in close:
        norm = float(np.linalg.norm(c.gradient))
        if norm > 1e-12:
            g += c.gradient / norm
    fid = robot.frame_id(robot.check_tip(tip))
    data = robot.thread_data()
    J = pin.computeFrameJacobian(
        robot.model, data, robot.to_q(values), fid, pin.LOCAL_WORLD_ALIGNED
    )
    N = np.eye(robot.n) - np.linalg.pinv(J, rcond=1e-6) @ J
    step = N @ g
    norm = float(np.linalg.norm(step))
    if not math.isfinite(norm) or norm < 1e-9:
        return None
    out = values + (REPAIR_STEP / norm) * step
    lo = np.where(np.isfinite(robot.lower), robot.lower, -np.inf)
    hi = np.where(np.isfinite(robot.upper), robot.upper, np.inf)
    return np.clip(out, lo, hi)


__all__ = ["REPAIR_BAND", "REPAIR_STEP", "REPAIR_TRIES", "ClearResult", "Strategy", "solve_clear"]
