"""The IK solver: attempts from the seed, from a pose database, then random, within a budget."""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pinocchio as pin
from scipy.spatial import cKDTree

from ik_service.models.chain import Chain
from ik_service.models.robot import RobotModel
from ik_service.numerics.chain import fk_batch
from ik_service.numerics.turns import nearest_turns
from ik_service.solver import kernel, reference, task_search
from ik_service.solver.kernel import SearchStats
from ik_service.solver.lm import LM_RECORD
from ik_service.solver.task_search import TaskProblem
from ik_service.solver.tasks import AxisBounds, FrameTask, Posture
from ik_service.solver.types import IterationRecord, SolveOptions, SolveResult, Status

_DEFAULT_OPTIONS = SolveOptions()


@dataclass
class SeedDatabase:
    """Precomputed FK samples of one tip, searched by target pose.

    Each sample is stored twice (quaternion and its negative) so the Euclidean distance between
    ``[p, s q]`` features is a pose distance regardless of the quaternion's sign.
    """

    configs: np.ndarray
    tree: cKDTree
    rotation_scale: float

    @classmethod
    def build(
        cls, chain: Chain, size: int, rng: np.random.Generator, rotation_scale: float = 0.15
    ) -> SeedDatabase:
        """Sample ``size`` configurations within limits and index their tip poses."""
        lo = np.where(np.isfinite(chain.lower), chain.lower, -math.pi)
        hi = np.where(np.isfinite(chain.upper), chain.upper, math.pi)
        X = rng.uniform(lo, hi, size=(size, lo.size))
        P, Rs = fk_batch(chain.placement, chain.axis, chain.kind, chain.tip_placement, X)
        quats = _rotations_to_quats(Rs)
        feats = np.concatenate(
            [
                np.hstack([P, rotation_scale * quats]),
                np.hstack([P, -rotation_scale * quats]),
            ]
        )
        return cls(X, cKDTree(feats), rotation_scale)

    def nearest(self, pose: pin.SE3, k: int) -> np.ndarray:
        """Up to ``k`` distinct configurations whose tip poses are nearest ``pose``."""
        q = pin.Quaternion(pose.rotation).coeffs()
        feat = np.concatenate([pose.translation, self.rotation_scale * q])
        _, idx = self.tree.query(feat, k=2 * k)
        rows = np.atleast_1d(idx) % len(self.configs)
        _, first = np.unique(rows, return_index=True)
        return self.configs[rows[np.sort(first)][:k]]


def _rotations_to_quats(Rs: np.ndarray) -> np.ndarray:
    """(m, 3, 3) rotation matrices -> (m, 4) quaternions (x, y, z, w)."""
    from scipy.spatial.transform import Rotation

    return np.asarray(Rotation.from_matrix(Rs).as_quat())


@dataclass
class _TipContext:
    chain: Chain
    frame_id: int
    lim: np.ndarray
    full_chain: bool
    database: SeedDatabase | None = None


_NO_TRACE = np.empty((0, 4))


class _Search(NamedTuple):
    """What one search path (compiled or Pinocchio) found."""

    values: np.ndarray
    solved: bool
    timed_out: bool
    iterations: int
    attempts: int
    records: list[IterationRecord]
    position_residual: float
    rotation_residual: float


class IKSolver:
    """Numerical IK on one model (pure: no I/O, no threads; not thread-safe).

    The model is shared and immutable; what a solve writes (the per-tip contexts and seed
    databases, and its own writable copies of the chain arrays and limits that it hands to the
    compiled kernel) belongs to the solver, so one solver serves one caller at a time while other
    threads use the same model.

    Args:
        robot: the model.
        database_size: FK samples per tip in the seed database (0 disables it).
        database_seed: rng seed of the database samples.

    """

    def __init__(self, robot: RobotModel, database_size: int = 20_000, database_seed: int = 0):
        self.robot = robot
        self.database_size = database_size
        self.database_seed = database_seed
        self._tips: dict[str, _TipContext] = {}
        self._wrap = robot.full_turn.copy()
        self._lower = robot.lower.copy()
        self._upper = robot.upper.copy()
        self._mid = robot.mid_values()
        self._names = robot.joint_names

    def _tip(self, tip: str | None) -> _TipContext:
        key = tip or self.robot.default_tip
        ctx = self._tips.get(key)
        if ctx is None:
            key = self.robot.check_tip(tip)
            chain = self.robot.chain(key).copy()
            lim = np.ascontiguousarray(
                np.column_stack([chain.lower, chain.upper, chain.wrap.astype(float)])
            )
            full = bool(np.array_equal(chain.index, np.arange(self.robot.n)))
            ctx = _TipContext(chain, self.robot.frame_id(key), lim, full)
            self._tips[key] = ctx
        return ctx

    def warm_up(self, tips: list[str] | None = None) -> None:
        """Build chains and seed databases now (and compile the kernel) instead of on first use."""
        for tip in tips or list(self.robot.tips):
            self._database(self._tip(tip))
            reachable = self.robot.fk(self._mid, tip)
            far = pin.SE3(reachable.rotation, reachable.translation + 1e3)
            for record in (False, True):
                quick = SolveOptions(record=record, timeout_ms=1.0, rng_seed=0)
                self.solve(reachable, tip=tip, options=quick)
                self.solve(far, tip=tip, options=quick)
            self.solve_tasks([FrameTask(tip, far)], options=quick, posture=Posture(self._mid))

    def _database(self, ctx: _TipContext) -> SeedDatabase | None:
        if ctx.database is None and self.database_size > 0:
            rng = np.random.default_rng(self.database_seed)
            ctx.database = SeedDatabase.build(ctx.chain, self.database_size, rng)
        return ctx.database

    # -- solving ---------------------------------------------------------------------------------

    def solve(
        self,
        target: pin.SE3,
        seed: np.ndarray | None = None,
        options: SolveOptions | None = None,
        tip: str | None = None,
    ) -> SolveResult:
        """Solve IK for one target pose (world frame).

        Attempts start from the seed, then from the seed database's configurations whose tip
        poses are nearest the target, then from random configurations, until a solution is
        found (``speed`` mode) or the time budget ends (``distance`` mode).

        Args:
            target: desired tip pose.
            seed: joint values to start from (model order); the mid-limit pose if None.
            options: solver options.
            tip: tip frame; the model's default tip if None.

        Returns:
            The result; its values always lie within the joint limits.

        Raises:
            FrameNotFound: unknown tip.
            InvalidSeed: seed of the wrong size, not finite, or outside limits.

        """
        t0 = time.perf_counter()
        opts = options or _DEFAULT_OPTIONS
        ctx = self._tip(tip)
        seed_values = self._mid if seed is None else self.robot.check_values(seed, "seed")
        deadline = t0 + opts.timeout_ms * 1e-3
        if opts.error == "world" and opts.step == "task" and opts.damping == "adaptive":
            found = self._solve_fast(ctx, target, seed_values, opts, deadline)
        else:
            found = self._solve_reference(ctx, target, seed_values, opts, deadline)
        if found.solved:
            status = Status.SOLVED
        elif found.timed_out:
            status = Status.TIMED_OUT
        else:
            status = Status.NO_SOLUTION
        return SolveResult(
            joint_names=list(self._names),
            values=found.values,
            status=status,
            position_residual=found.position_residual,
            rotation_residual=found.rotation_residual,
            iterations=found.iterations,
            restarts=max(found.attempts + opts.first_start - 1, 0),
            elapsed_s=time.perf_counter() - t0,
            tip=ctx.chain.tip,
            trace=found.records,
        )

    def solve_tasks(
        self,
        tasks: Sequence[FrameTask],
        seed: np.ndarray | None = None,
        options: SolveOptions | None = None,
        bounds: AxisBounds | None = None,
        posture: Posture | None = None,
    ) -> SolveResult:
        """Solve for several tip targets at once, with per-axis bounds and a posture (all optional).

        The search is :mod:`ik_service.solver.task_search` on its own compiled attempt (the plain
        :meth:`solve` never comes here). Starts: the seed, the seed databases' neighbours of the
        targets (start k: each tip's k-th nearest), then random values of every joint on a tip's
        chain. ``options.error``, ``step`` and ``damping`` are not used (world-aligned error, LM
        damping); in ``distance`` mode the solution nearest the posture (else the seed) is
        returned.

        Returns:
            The result; ``position_residual`` and ``rotation_residual`` are the worst tip's,
            ``tasks`` holds every tip's, ``tip`` is the first target's.

        Raises:
            FrameNotFound: an unknown tip. InvalidTarget: no targets, or a tip given twice.
            InvalidSeed: a seed or posture of the wrong size, not finite, or outside limits.
        """
        t0 = time.perf_counter()
        opts = options or _DEFAULT_OPTIONS
        tasks, posture = task_search.checked(self.robot, tasks, posture)
        tips = [t.tip for t in tasks]
        seed_values = self._mid if seed is None else self.robot.check_values(seed, "seed")
        problem = TaskProblem(self.robot, tasks, opts, bounds, posture)
        contexts = [self._tip(t) for t in tips]

        def near() -> np.ndarray:  # each tip's database neighbours of its target, row by row
            out = np.tile(seed_values, (6, 1))
            for ctx, task in zip(contexts, tasks, strict=True):
                db = self._database(ctx)
                if db is None:
                    return out[:0]
                rows = db.nearest(task.target, 6)
                out[: len(rows), ctx.chain.index] = rows
            return out

        chains = [c.chain.index for c in contexts]
        every = task_search.starts(self.robot, seed_values, chains, near, opts.rng_seed)
        starts = itertools.islice(every, opts.first_start, None)
        reference = seed_values if posture is None else posture.values
        limits = (self._lower, self._upper, self._wrap)
        deadline = t0 + opts.timeout_ms * 1e-3
        found = task_search.search(
            problem, starts, reference, limits, deadline, opts.max_restarts - opts.first_start + 1
        )
        status = Status.SOLVED if found.solved else Status.NO_SOLUTION
        if found.timed_out:
            status = Status.TIMED_OUT
        residuals = problem.residuals(found.final)
        return SolveResult(
            joint_names=list(self._names),
            values=found.values,
            status=status,
            position_residual=max(r.position for r in residuals),
            rotation_residual=max(r.rotation for r in residuals),
            iterations=found.iterations,
            restarts=max(found.attempts + opts.first_start - 1, 0),
            elapsed_s=time.perf_counter() - t0,
            tip=tips[0],
            tasks=residuals,
        )

    def _solve_fast(
        self,
        ctx: _TipContext,
        target: pin.SE3,
        seed: np.ndarray,
        opts: SolveOptions,
        deadline: float,
    ) -> _Search:
        chain = ctx.chain
        idx = chain.index
        full = ctx.full_chain
        target_m = np.asarray(target.homogeneous[:3], order="C")
        distance = opts.mode == "distance"
        trace = np.empty((4096, 4)) if opts.record else _NO_TRACE
        params = opts.kernel_record
        seed_c = seed if full else np.ascontiguousarray(seed[idx])
        out = np.empty(idx.size)
        rng_seed = 0 if opts.rng_seed is None else int(opts.rng_seed) % (2**32)
        args = (chain.placement, chain.axis, chain.kind, chain.tip_placement, ctx.lim, target_m)
        # First the seed alone (most targets end here), then database neighbours and random.
        skip = opts.first_start
        if skip == 0:
            first = SearchStats._make(
                kernel.solve_chain(
                    *args, params, LM_RECORD, seed_c[None, :], seed_c, 0, rng_seed, deadline, out,
                    trace, 0, 0,
                )
            )  # fmt: skip
        else:  # resume a search whose first starts were already tried
            out[:] = seed_c
            first = SearchStats(False, 0, 0, math.inf, math.inf, False, 0)
        stats = first
        iterations, attempts, solved = first.iterations, first.attempts, first.solved
        trace_end = first.trace_end
        timed_out = False
        if (not solved or distance) and opts.max_restarts > 0:
            best = out.copy()
            db = self._database(ctx)
            # Start i + 1 is database neighbour i; random starts follow; max_restarts is the
            # index of the last start (the seed is start 0).
            every = db.nearest(target, 6) if db is not None else np.empty((0, idx.size))
            start = max(skip, 1)
            starts = every[start - 1 : opts.max_restarts]
            n_random = max(opts.max_restarts - max(start, 1 + len(every)) + 1, 0)
            second = SearchStats._make(kernel.solve_chain(
                *args, params, LM_RECORD, np.ascontiguousarray(starts), seed_c, n_random, rng_seed,
                deadline, out, trace, first.trace_end, first.attempts,
            ))  # fmt: skip
            iterations += second.iterations
            attempts += second.attempts
            timed_out = second.timed_out
            trace_end = second.trace_end
            if solved and second.solved:
                # distance mode: keep the nearer of the two solutions
                keep_first = np.sum((best - seed_c) ** 2) <= np.sum((out - seed_c) ** 2)
            else:
                keep_first = solved or (
                    not second.solved
                    and approximation_score(first.position_error, first.rotation_error, opts)
                    <= approximation_score(second.position_error, second.rotation_error, opts)
                )
            if keep_first:
                out = best
            else:
                stats = second
            solved = solved or second.solved
        if full:
            values = out
        else:
            values = seed.copy()
            values[idx] = out
        records: list[IterationRecord] = []
        if opts.record:
            rows = min(trace_end, len(trace))
            records = [
                IterationRecord(int(r[0]), float(r[1]), float(r[2]), float(r[3]))
                for r in trace[:rows]
            ]
        pos_res, rot_res = stats.position_error, stats.rotation_error
        if not math.isfinite(pos_res):  # no attempt ran (a resumed search out of starts)
            pose = self.robot.fk(values, chain.tip)
            pos_res = float(np.linalg.norm(target.translation - pose.translation))
            rot_res = float(np.linalg.norm(pin.log3(target.rotation @ pose.rotation.T)))
        return _Search(values, solved, timed_out, iterations, attempts, records, pos_res, rot_res)

    def _solve_reference(
        self,
        ctx: _TipContext,
        target: pin.SE3,
        seed: np.ndarray,
        opts: SolveOptions,
        deadline: float,
    ) -> _Search:
        rng = np.random.default_rng(opts.rng_seed)
        best: tuple[float, np.ndarray, float, float] | None = None
        solutions: list[np.ndarray] = []
        records: list[IterationRecord] = []
        iterations = attempts = 0
        timed_out = False
        starts = itertools.islice(self._starts(ctx, seed, rng, target), opts.first_start, None)
        for start in starts:
            if attempts + opts.first_start > opts.max_restarts:
                break
            if attempts > 0 and time.perf_counter() >= deadline:
                timed_out = True
                break
            res = reference.lm_attempt(self.robot, ctx.frame_id, target, start, opts, self._wrap)
            if opts.record:
                records.extend(IterationRecord(attempts, *r) for r in res.trace)
            attempts += 1
            iterations += res.iterations
            score = approximation_score(res.position_error, res.rotation_error, opts)
            if best is None or score < best[0]:
                best = (score, res.values, res.position_error, res.rotation_error)
            if res.converged:
                values = res.values.copy()
                nearest_turns(values, seed, self._lower, self._upper, self._wrap)
                solutions.append(values)
                if opts.mode == "speed":
                    break
        if solutions:
            dists = [float(np.sum((v - seed) ** 2)) for v in solutions]
            values = solutions[int(np.argmin(dists))]
        else:
            assert best is not None
            values = best[1]
        pose = self.robot.fk(values, ctx.chain.tip)
        p, R = pose.translation, pose.rotation
        pos_res = float(np.linalg.norm(target.translation - p))
        rot_res = float(np.linalg.norm(pin.log3(target.rotation @ R.T)))
        solved = bool(solutions)
        timed_out = timed_out and not solved
        return _Search(values, solved, timed_out, iterations, attempts, records, pos_res, rot_res)

    def _starts(
        self, ctx: _TipContext, seed: np.ndarray, rng: np.random.Generator, target: pin.SE3
    ) -> Iterator[np.ndarray]:
        """Start configurations: the seed, database neighbours of the target, then random."""
        yield seed
        db = self._database(ctx)
        idx = ctx.chain.index
        if db is not None:
            for row in db.nearest(target, 6):
                start = seed.copy()
                start[idx] = row
                yield start
        while True:
            start = seed.copy()
            start[idx] = self.robot.random_values(rng)[idx]
            yield start


def approximation_score(position_error: float, rotation_error: float, opts: SolveOptions) -> float:
    """Squared distance to success in tolerances: how approximations are ranked.

    ``(|e_p| / tol_p)^2 + (|e_R| / tol_R)^2``, each term only where its weight is not 0; both
    search paths, and a search resumed in another process, rank by it.
    """
    s = 0.0
    if opts.position_weight > 0:
        s += (position_error / opts.position_tolerance) ** 2
    if opts.orientation_weight > 0:
        s += (rotation_error / opts.rotation_tolerance) ** 2
    return float(s)
