"""The search of a task solve: stacked tips, per-axis bounds, posture.

Chosen by :meth:`~ik_service.solver.IKSolver.solve_tasks` only; a plain solve never comes here
(the compiled single-tip kernel stays as it is). :mod:`ik_service.solver.tasks` defines the
problem; :class:`TaskProblem` holds it, runs its attempts in the compiled
:mod:`ik_service.solver.task_kernel` and keeps the same math in numpy and Pinocchio
(:meth:`TaskProblem.evaluate`, :meth:`TaskProblem.reference_attempt`) as the reference the tests
compare; :func:`search` runs the restarts. The math:

- the residual stacks one block per tip, ``r_i = s_i (B_i e_i - clip(B_i e_i, -b, b))`` with
  ``s_i = diag(sqrt(w_i w_p) I3, sqrt(w_i w_o) I3)``, and its matching Jacobian
  ``J_i = s_i M_i B_i [J_p; Jlog3(R_d R^T) J_w]`` (``M_i`` zeroes the rows of axes within their
  bound), all tips from one ``computeJointJacobians`` (the tips of a tree share joints);
- with a posture, ``n`` more rows ``sqrt(w_q) (q_post - q)`` with Jacobian ``sqrt(w_q) I``;
- the step is the joint-space LM step ``dx = (J^T J + rho I)^-1 J^T r`` (``(6k + n) x n``
  stacks: the joint form is the smaller system), damping ``rho = lambda E + rho_min`` on the
  schedule of :mod:`ik_service.solver.lm`, joint limits as in the kernel (clamp, drop the
  blocked columns, recompute).

An attempt with a posture has two phases: LM on the task and posture rows together (it settles
where the pull of the posture balances the targets), then LM on the task rows alone from there,
whose damped minimum-norm steps meet the targets close to where phase one ended. Without a posture
the attempt is phase two alone.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator, Sequence
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from ik_service.errors import InvalidTarget
from ik_service.models.robot import RobotModel
from ik_service.numerics.turns import limit_values, nearest_turns
from ik_service.solver import task_kernel
from ik_service.solver.lm import LM, LM_RECORD
from ik_service.solver.tasks import AxisBounds, FrameTask, Posture, TaskResidual
from ik_service.solver.types import SolveOptions

_WORLD = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_EMPTY = np.empty(0)


class Evaluation(NamedTuple):
    """The stacked residual at one configuration."""

    E: float
    """Cost ``r^T r / 2``."""
    r: np.ndarray
    J: np.ndarray
    position: np.ndarray
    """(k,) position residual norm per tip [m] (beyond the bounds)."""
    rotation: np.ndarray
    """(k,) rotation residual norm per tip [rad] (beyond the bounds)."""
    solved: bool


class AttemptOutcome(NamedTuple):
    """One attempt: converged or not, iterations, and the evaluation at its end."""

    converged: bool
    iterations: int
    x: np.ndarray
    final: Evaluation


class TaskProblem:
    """The stacked problem of one task solve on one model (scratch of one caller).

    Args:
        robot: the model.
        tasks: one or more tip targets.
        options: tolerances, weights, LM options.
        bounds: per-axis bounds (all tips), or None.
        posture: the preferred configuration, or None.
    """

    def __init__(
        self,
        robot: RobotModel,
        tasks: Sequence[FrameTask],
        options: SolveOptions,
        bounds: AxisBounds | None = None,
        posture: Posture | None = None,
    ) -> None:
        self.robot, self.tasks, self.opts = robot, tuple(tasks), options
        self.frame_ids = [robot.frame_id(t.tip) for t in tasks]
        k, n = len(tasks), robot.n
        self.n = n
        self.rows = 6 * k
        sp, so = math.sqrt(options.position_weight), math.sqrt(options.orientation_weight)
        self.scale = np.array(
            [[sp * math.sqrt(t.weight)] * 3 + [so * math.sqrt(t.weight)] * 3 for t in tasks]
        )
        self.basis = [
            t.target.rotation.T.copy() if bounds is not None and bounds.frame == "tip" else None
            for t in tasks
        ]
        self.bounds = None if bounds is None else bounds.bounds
        self.posture = posture if posture is not None and posture.weight > 0 else None
        self.check_p = options.position_weight > 0
        self.check_r = options.orientation_weight > 0
        self._e = np.empty(6)
        self.arrays = self._arrays(bounds)

    def _arrays(self, bounds: AxisBounds | None) -> task_kernel.TaskArrays:
        """The padded arrays of the compiled attempt."""
        robot, tasks = self.robot, self.tasks
        chains = [robot.chain(t.tip) for t in tasks]
        k, m = len(chains), max(len(c.index) for c in chains)
        placement = np.tile(np.eye(4), (k, m, 1, 1))
        axis = np.zeros((k, m, 3))
        kind = np.zeros((k, m), dtype=chains[0].kind.dtype)
        index = np.zeros((k, m), dtype=chains[0].index.dtype)
        for i, c in enumerate(chains):
            j = len(c.index)
            placement[i, :j], axis[i, :j], kind[i, :j], index[i, :j] = (
                c.placement,
                c.axis,
                c.kind,
                c.index,
            )
        post = self.posture
        return task_kernel.TaskArrays(
            placement, axis, kind, np.array([c.tip_placement for c in chains]), index,
            np.array([len(c.index) for c in chains], dtype=np.int64),
            np.array([t.target.rotation for t in tasks]),
            np.array([t.target.translation for t in tasks]),
            np.ascontiguousarray(self.scale), bounds is not None and bounds.frame == "tip",
            np.zeros(6) if bounds is None else np.array(bounds.bounds), bounds is not None,
            np.zeros(self.n) if post is None else np.array(post.values, dtype=float),
            0.0 if post is None else math.sqrt(post.weight),
            np.array([self.opts.position_tolerance, self.opts.rotation_tolerance]),
            np.array([self.check_p, self.check_r]),
        )  # fmt: skip

    def evaluate(self, x: np.ndarray, with_posture: bool) -> Evaluation:
        """Residual, Jacobian and per-tip norms at joint values ``x`` (see the module docstring)."""
        robot, opts = self.robot, self.opts
        model, data = robot.model, robot.thread_data()
        post = with_posture and self.posture is not None
        m = self.rows + (self.n if post else 0)
        r = np.empty(m)
        J = np.zeros((m, self.n))
        pos = np.empty(len(self.tasks))
        rot = np.empty(len(self.tasks))
        pin.computeJointJacobians(model, data, robot.to_q(x))
        e = self._e
        for i, (task, fid) in enumerate(zip(self.tasks, self.frame_ids, strict=True)):
            pose = pin.updateFramePlacement(model, data, fid)
            R_err = task.target.rotation @ pose.rotation.T
            e[:3] = task.target.translation - pose.translation
            e[3:] = pin.log3(R_err)
            Ji = np.array(pin.getFrameJacobian(model, data, fid, _WORLD))
            Ji[3:] = pin.Jlog3(R_err) @ Ji[3:]
            B = self.basis[i]
            if B is not None:
                e[:3], e[3:] = B @ e[:3], B @ e[3:]
                Ji[:3], Ji[3:] = B @ Ji[:3], B @ Ji[3:]
            if self.bounds is not None:
                inside = np.abs(e) <= self.bounds
                e = e - np.clip(e, -self.bounds, self.bounds)
                Ji[inside] = 0.0
            pos[i] = math.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2)
            rot[i] = math.sqrt(e[3] ** 2 + e[4] ** 2 + e[5] ** 2)
            s = self.scale[i]
            r[6 * i : 6 * i + 6] = s * e
            J[6 * i : 6 * i + 6] = s[:, None] * Ji
            e = self._e
        if post:
            assert self.posture is not None
            w = math.sqrt(self.posture.weight)
            r[self.rows :] = w * (self.posture.values - x)
            J[self.rows :] = w * np.eye(self.n)
        solved = bool(
            (not self.check_p or pos.max() <= opts.position_tolerance)
            and (not self.check_r or rot.max() <= opts.rotation_tolerance)
        )
        return Evaluation(0.5 * float(r @ r), r, J, pos, rot, solved)

    def residuals(self, ev: Evaluation) -> list[TaskResidual]:
        """Per-tip residuals of an evaluation."""
        return [
            TaskResidual(t.tip, float(p), float(q))
            for t, p, q in zip(self.tasks, ev.position, ev.rotation, strict=True)
        ]

    def score(self, ev: Evaluation) -> float:
        """Squared distance to success in tolerances of the worst tip (ranks approximations)."""
        s = 0.0
        if self.check_p:
            s += float(ev.position.max() / self.opts.position_tolerance) ** 2
        if self.check_r:
            s += float(ev.rotation.max() / self.opts.rotation_tolerance) ** 2
        return s

    # -- one attempt ----------------------------------------------------------------------------

    def attempt(
        self,
        x0: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        wrap: np.ndarray,
        posture: bool = True,
    ) -> AttemptOutcome:
        """From ``x0``: the posture phase (if there is a posture and ``posture``), then the task.

        Compiled (:mod:`ik_service.solver.task_kernel`); :meth:`reference_attempt` is the same
        in numpy and Pinocchio. The outcome's ``final`` holds the per-tip norms (``E``, ``r``
        and ``J`` are not filled in).
        """
        a, x, iterations = self.arrays, x0.copy(), 0
        k = len(self.tasks)
        pos, rot = np.empty(k), np.empty(k)
        chains = (a.placement, a.axis, a.kind, a.tip, a.joint_index, a.joint_count, a.target_R,
                  a.target_p, a.scale, a.tip_frame, a.bounds, a.has_bounds, a.posture,
                  a.posture_sw, a.tolerances, a.checks)  # fmt: skip
        rest = (self.opts.kernel_record, LM_RECORD, lower, upper, wrap, x)
        if posture and self.posture is not None:
            iterations += task_kernel.lm_phase(*chains, True, *rest, pos, rot)[1]
        solved, it = task_kernel.lm_phase(*chains, False, *rest, pos, rot)
        final = Evaluation(math.nan, _EMPTY, _EMPTY, pos, rot, solved)
        return AttemptOutcome(solved, iterations + it, x, final)

    def reference_attempt(
        self,
        x0: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        wrap: np.ndarray,
        posture: bool = True,
    ) -> AttemptOutcome:
        """:meth:`attempt` in numpy and Pinocchio (the readable version the tests compare)."""
        x, iterations = x0.copy(), 0
        if posture and self.posture is not None:
            _, it, x, _ = self._lm(x, True, lower, upper, wrap)
            iterations += it
        converged, it, x, final = self._lm(x, False, lower, upper, wrap)
        return AttemptOutcome(converged, iterations + it, x, final)

    def _lm(
        self,
        x: np.ndarray,
        with_posture: bool,
        lower: np.ndarray,
        upper: np.ndarray,
        wrap: np.ndarray,
    ) -> AttemptOutcome:
        opts, n = self.opts, self.n
        eye = np.eye(n)
        blocked = np.zeros(n, dtype=np.bool_)
        ev = self.evaluate(x, with_posture)
        lam, stall, steps = opts.lm_lambda, 0, 0
        while not (not with_posture and ev.solved) and steps < opts.max_iterations:
            steps += 1
            rho = lam * ev.E + opts.rho
            A = ev.J.T @ ev.J + rho * eye
            g = ev.J.T @ ev.r
            try:
                dx = np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                break
            x_new = x + opts.alpha * dx
            if limit_values(x_new, lower, upper, wrap, blocked) > 0:
                free = ~blocked
                dx = np.zeros(n)
                dx[free] = np.linalg.solve(A[np.ix_(free, free)], g[free])
                x_new = x + opts.alpha * dx
                limit_values(x_new, lower, upper, wrap, blocked)
            new = self.evaluate(x_new, with_posture)
            if new.E < ev.E:
                stall = stall + 1 if new.E > LM.stall_ratio * ev.E else 0
                x, ev = x_new, new
                lam = max(lam * LM.lambda_down, LM.lambda_floor)
            else:
                lam = lam * LM.lambda_up + LM.lambda_bump
                stall += 1
            if stall >= LM.max_stalls or lam > LM.lambda_max:
                break
        return AttemptOutcome(ev.solved and not with_posture, steps, x, ev)


def checked(
    robot: RobotModel, tasks: Sequence[FrameTask], posture: Posture | None
) -> tuple[list[FrameTask], Posture | None]:
    """The tasks with their tips resolved, and the posture with checked values.

    Raises:
        FrameNotFound: an unknown tip. InvalidTarget: no targets, or a tip given twice.
        InvalidSeed: a posture of the wrong size, not finite, or outside limits.
    """
    if not tasks:
        raise InvalidTarget("a task solve needs at least one tip target")
    tips = [robot.check_tip(t.tip) for t in tasks]
    if len(set(tips)) != len(tips):
        raise InvalidTarget(f"each tip may have one target; got tips {tips}")
    out = [
        t if t.tip == tip else dataclasses.replace(t, tip=tip)
        for t, tip in zip(tasks, tips, strict=True)
    ]
    if posture is not None:
        posture = dataclasses.replace(posture, values=robot.check_values(posture.values, "posture"))
    return out, posture


def starts(
    robot: RobotModel,
    seed: np.ndarray,
    chains: Sequence[np.ndarray],
    neighbours: Callable[[], np.ndarray],
    rng_seed: int | None,
) -> Iterator[np.ndarray]:
    """Start configurations: the seed, ``neighbours()``, then random values of the chains' joints.

    ``chains`` are the tips' ``Chain.index`` arrays; ``neighbours()`` (called only when the seed
    does not do) gives whole start configurations (k, n). A random start is the seed with uniform
    random values of every chain joint within limits (the generator made lazily too: most solves
    end at the seed).
    """
    yield seed
    yield from neighbours()
    index = np.unique(np.concatenate(chains))
    rng = np.random.default_rng(rng_seed)
    while True:
        start = seed.copy()
        start[index] = robot.random_values(rng)[index]
        yield start


class TaskSearch(NamedTuple):
    """What :func:`search` found."""

    values: np.ndarray
    solved: bool
    timed_out: bool
    iterations: int
    attempts: int
    final: Evaluation
    """The evaluation at ``values`` (task rows only)."""


def search(
    problem: TaskProblem,
    starts: Iterator[np.ndarray],
    reference: np.ndarray,
    limits: tuple[np.ndarray, np.ndarray, np.ndarray],
    deadline: float,
    max_attempts: int,
) -> TaskSearch:
    """Attempts from ``starts`` until solved (speed mode) or until the budget ends (distance mode).

    Args:
        problem: the stacked problem.
        starts: start configurations within limits (the first is always tried).
        reference: (n,) what distance mode minimises ``|q - reference|`` to (the posture when there
            is one, else the seed); also the reference of the 2 pi shifts of full-turn joints.
        limits: ``(lower, upper, full_turn)`` (n,) each.
        deadline: ``time.perf_counter()`` value after which no attempt starts.
        max_attempts: attempts at most.
    """
    lower, upper, wrap = limits
    distance = problem.opts.mode == "distance"
    best: tuple[float, np.ndarray, Evaluation] | None = None
    solution: tuple[float, np.ndarray, Evaluation] | None = None
    iterations = attempts = 0
    timed_out = False
    for start in starts:
        if attempts >= max_attempts:
            break
        if attempts > 0 and time.perf_counter() >= deadline:
            timed_out = True
            break
        # With a posture, every other attempt skips the posture phase: the pull lands many
        # starts in one basin, and a plain attempt escapes it (its solution is refined below).
        out = problem.attempt(start, lower, upper, wrap, posture=attempts % 2 == 0)
        attempts += 1
        iterations += out.iterations
        if out.converged:
            x = out.x.copy()
            nearest_turns(x, reference, lower, upper, wrap)
            d = float(np.sum((x - reference) ** 2))
            if solution is None or d < solution[0]:
                solution = (d, x, out.final)
            if not distance:
                break
        elif solution is None:
            score = problem.score(out.final)
            if best is None or score < best[0]:
                best = (score, out.x.copy(), out.final)
    if solution is not None and problem.posture is not None:
        # Tie-break toward the posture: from the solution, posture phase then task phase again.
        out = problem.attempt(solution[1], lower, upper, wrap)
        iterations += out.iterations
        if out.converged:
            x = out.x.copy()
            nearest_turns(x, reference, lower, upper, wrap)
            d = float(np.sum((x - reference) ** 2))
            if d < solution[0]:
                solution = (d, x, out.final)
    chosen = solution or best
    assert chosen is not None
    solved = solution is not None
    return TaskSearch(chosen[1], solved, timed_out and not solved, iterations, attempts, chosen[2])
