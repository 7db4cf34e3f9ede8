"""Solver worker processes: a registry with warmed solvers, answering jobs from the pool.

Each worker process (:func:`worker_main`) holds its own :class:`~ik_service.models.Registry` and
one ``IKSolver`` per model, and answers the jobs of :mod:`ik_service.wire.jobs` one at a time on
its pipe. :class:`SolverState` is also what the service process uses for its in-process first
pass (:mod:`ik_service.wire.solves`), so both produce replies of the same content. The pool that
feeds the workers is :mod:`ik_service.wire.pool`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
import traceback
from multiprocessing.connection import Connection
from typing import Any

import ik_contract
import msgpack
from ik_contract.codes import Code

from ik_service.collision import CollisionChecker, RobotGeometry, Scene, geometry_for
from ik_service.collision.solve import ClearResult, solve_clear
from ik_service.errors import IKError, InvalidModel, InvalidOptions, MalformedRequest
from ik_service.models import Registry
from ik_service.solver import IKSolver, SolveResult
from ik_service.wire import forkserver, handlers, jobs
from ik_service.wire.codec import VERSION, encode, error_body, result_item
from ik_service.wire.config import Limits
from ik_service.wire.scenes import scene_of_request

log = logging.getLogger("ik_service.wire.worker")

READY = b"ready"
"""What a worker sends once its models are loaded and warm (before any job)."""


def trace_of(
    model: str,
    request: dict[str, Any],
    index: int,
    target: dict[str, Any],
    seed: Any,
    result: SolveResult,
) -> dict[str, Any]:
    """The plain-data trace of one solve (the fields of ``solves.SolveTrace``)."""
    return {
        "model": model,
        "request_id": request.get("request_id"),
        "index": index,
        "target": target,
        "seed": None if seed is None else [float(x) for x in seed],
        "result": result.to_dict(),
        "trace": [[r.attempt, r.position_error, r.rotation_error, r.damping] for r in result.trace],
    }


class SolverState:
    """A registry with one warmed ``IKSolver`` per model, and the job handling around it.

    Args:
        presets: preset models to load when ``registry`` is None (None: every preset).
        limits: the service's limits (option ranges).
        registry: an existing registry to share (the service process passes its own).
        warm: build and warm a solver per model now (see :meth:`warm`).
    """

    def __init__(
        self,
        presets: list[str] | None,
        limits: Limits,
        registry: Registry | None = None,
        warm: bool = True,
    ) -> None:
        self.registry = (
            Registry.with_presets(presets, limits.measured_tolerance)
            if registry is None
            else registry
        )
        self.limits = limits
        self.solvers: dict[str, IKSolver] = {}
        self.failed: dict[str, str] = {}
        """Models whose registration failed in this process, with the reason."""
        self.urdfs: dict[str, str] = {}
        """URDF text of the models registered in this process (their collision geometry)."""
        self._geometries: dict[str, RobotGeometry] = {}
        self._checkers: dict[str, tuple[tuple[Any, ...], CollisionChecker]] = {}
        if warm:
            for robot in list(self.registry):
                self.warm(robot.id)

    def warm(self, model: str) -> IKSolver:
        """Build the model's solver and warm it (every tip's seed database, every kernel path).

        ``IKSolver.warm_up`` builds the seed databases and runs quick solves (reachable and
        unreachable, with and without recording), so no request pays a compile or a build.
        """
        solver = self.solvers.get(model)
        if solver is None or solver.robot is not self.registry.get(model):
            solver = IKSolver(self.registry.get(model))
        solver.warm_up()
        if self.registry.get(model) is solver.robot:  # not replaced meanwhile
            self.solvers[model] = solver  # published only once warm (the fast path looks it up)
        return solver

    def solver(self, model: str) -> IKSolver:
        """The model's solver (built and warmed on first use)."""
        s = self.solvers.get(model)
        return self.warm(model) if s is None else s

    def solve_request(
        self,
        model: str,
        request: dict[str, Any],
        trace: bool,
        offset: int | None = None,
        timeout_ms: float | None = None,
        first_start: int = 0,
        slice_ms: float | None = None,
    ) -> tuple[list[dict[str, Any]], list[Any]]:
        """Solve every target of a request; per-target result items and (optional) traces.

        Args:
            model: model id.
            request: the (checked) solve request, or a batch chunk.
            trace: record per-iteration traces.
            offset: for a batch chunk, index of its first target in the whole batch; each target
                of a chunk is checked against the pose schema here (the service process checked
                the rest of the request), a bad one gives a MALFORMED_REQUEST result.
            timeout_ms: time budget [ms] replacing the request's, or None.
            first_start: start configurations the first pass already tried; the search resumes
                after them (``SolveOptions.first_start``).
            slice_ms: no target is started once this long [ms] has passed since the first one
                (which always runs); the results then cover the first targets only. None: all.
        """
        if model in self.failed:
            raise InvalidModel(
                f"model '{model}' could not be loaded by this worker: {self.failed[model]}"
            )
        robot = self.registry.get(model)
        solver = self.solver(model)
        opts = handlers.options(request, self.limits, record=trace)
        if timeout_ms is not None or first_start:
            opts = dataclasses.replace(
                opts,
                timeout_ms=opts.timeout_ms if timeout_ms is None else timeout_ms,
                first_start=first_start,
            )
        seed = handlers.seed(robot, request)
        tip = robot.check_tip(request.get("tip"))
        extras = handlers.task_extras(robot, request)
        targets: list[dict[str, Any] | None]
        if "tasks" in request:
            targets = [None]
        else:
            targets = request["targets"] if "targets" in request else [request["target"]]
        results: list[dict[str, Any]] = []
        traces: list[Any] = []
        check_pose = ik_contract.definition_validator("pose") if offset is not None else None
        avoid = bool(request.get("avoid_collisions"))
        margin = float(request.get("collision_margin", DEFAULT_MARGIN))
        checker = self.checker(model, scene_of_request(request)) if avoid else None
        t0 = time.perf_counter()
        for i, t in enumerate(targets):
            if slice_ms is not None and i > 0 and (time.perf_counter() - t0) * 1e3 >= slice_ms:
                break
            where = "target" if offset is None else f"targets[{offset + i}]"
            try:
                if check_pose is not None:
                    try:
                        check_pose(t)
                    except ik_contract.JsonSchemaValueException as exc:
                        path = ["targets", offset + i, *ik_contract.error_path(exc)]  # type: ignore[operator]
                        raise MalformedRequest(f"{where}: {exc.message}", path) from None
                if extras is not None:
                    if checker is not None:
                        raise InvalidOptions(
                            "avoid_collisions cannot be combined with tasks, posture or "
                            "tolerance.axes yet; send them in separate requests"
                        )
                    tasks = handlers.frame_tasks(request, t, tip, where)
                    res = solver.solve_tasks(tasks, seed, opts, extras.bounds, extras.posture)
                else:
                    assert t is not None  # only a request with tasks has no target
                    pose = handlers.target_pose(t, where)
                    if checker is None:
                        res = solver.solve(pose, seed, opts, tip)
                    else:
                        clear = solve_clear(solver, checker, pose, seed, opts, tip, margin)
                        res = clear.result
            except IKError as exc:
                results.append(result_item(exc))
                continue
            fields = handlers.result_fields(res)
            if checker is not None:
                fields.update(clear_fields(clear, margin))
            results.append(fields)
            if trace:
                shown = t if t is not None else request["tasks"][0]["target"]
                traces.append(trace_of(model, request, (offset or 0) + i, shown, seed, res))
        return results, traces

    def checker(self, model: str, scene: Scene) -> CollisionChecker:
        """The model's collision checker for ``scene`` (built on first use, kept per model).

        Raises:
            InvalidModel: the model's collision geometry cannot be built.
        """
        key = (scene.version, scene.obstacles)
        held = self._checkers.get(model)
        if held is not None and held[0] == key:
            return held[1]
        geometry = self._geometries.get(model)
        if geometry is None:
            geometry = geometry_for(self.registry.get(model), self.urdfs.get(model))
            self._geometries[model] = geometry
        checker = CollisionChecker(geometry, scene)
        self._checkers[model] = (key, checker)
        return checker

    def handle(self, job: jobs.Job) -> jobs.Answer:
        """Answer one job; every failure becomes an answer, never a crash."""
        if isinstance(job, jobs.SolveJob):
            return self._solve(job)
        if isinstance(job, jobs.ChunkJob):
            return self._chunk(job)
        if isinstance(job, jobs.RegisterJob):
            return self._register(job)
        if job.model in self.registry:  # not there (never loaded here): nothing to do
            self.registry.remove(job.model)
        self.solvers.pop(job.model, None)
        self.failed.pop(job.model, None)
        self.forget_collisions(job.model)
        return jobs.Ack()

    def forget_collisions(self, model: str) -> None:
        """Drop a model's collision geometry and checker (its model changed or went)."""
        self.urdfs.pop(model, None)
        self._geometries.pop(model, None)
        self._checkers.pop(model, None)

    def _solve(self, job: jobs.SolveJob) -> jobs.Answer:
        request = msgpack.unpackb(job.request, raw=False)
        rid = request.get("request_id")
        try:
            results, traces = self.solve_request(
                job.model, request, job.trace, None, job.timeout_ms, job.first_start
            )
        except Exception as exc:  # every failure becomes a reply
            if not isinstance(exc, IKError):
                log.error("solve failed: %s", traceback.format_exc())
            return jobs.SolveAnswer(encode(error_body(rid, exc)))
        reply = encode({"v": VERSION, "request_id": rid, **results[0]})
        return jobs.SolveAnswer(reply, traces or None)

    def _chunk(self, job: jobs.ChunkJob) -> jobs.Answer:
        request = msgpack.unpackb(job.request, raw=False)
        try:
            results, traces = self.solve_request(
                job.model, request, job.trace, job.offset, slice_ms=job.slice_ms
            )
        except Exception as exc:
            if not isinstance(exc, IKError):
                log.error("batch failed: %s", traceback.format_exc())
            results = [result_item(exc)] * len(request["targets"])
            traces = []
        packed = b"".join(encode(r) for r in results)
        solved = sum(1 for r in results if r["error_code"] == Code.SUCCESS)
        return jobs.ChunkAnswer(len(results), solved, packed, traces or None)

    def _register(self, job: jobs.RegisterJob) -> jobs.Answer:
        try:
            handlers.register(self.registry, job.model, job.registration().request(), self.limits)
            self.forget_collisions(job.model)
            self.urdfs[job.model] = job.urdf
            self.warm(job.model)
        except Exception as exc:  # recorded: its solves get a clear error, not a traceback
            reason = exc.message if isinstance(exc, IKError) else f"{type(exc).__name__}: {exc}"
            self.failed[job.model] = reason
            return jobs.Failed(int(Code.INVALID_MODEL), reason)
        return jobs.Ack()


DEFAULT_MARGIN = 0.005
"""``collision_margin`` of a request that gives none [m]."""


def clear_fields(clear: ClearResult, margin: float) -> dict[str, Any]:
    """The ``collision`` field of a collision-free solve's result (and its failure message)."""
    prox = clear.proximity
    out: dict[str, Any] = {
        "collision": {
            "min_distance": prox.distance if math.isfinite(prox.distance) else None,
            "pair": [p for p in prox.pair if p],
            "margin": margin,
        }
    }
    if not clear.result.success and math.isfinite(prox.distance):
        out["message"] = (
            f"no collision-free solution keeping {margin:g} m on every pair within the budget "
            f"({clear.candidates} pose solutions checked); the best one brings "
            f"{prox.describe()}"
        )
    return out


def worker_main(
    conn: Connection, presets: list[str] | None, limits: dict[str, Any], level: int
) -> None:
    """Entry point of a worker process: warm state, then answer jobs until the pipe closes.

    The state is the fork server's (:mod:`ik_service.wire.preloaded`) when it was built for
    these presets and limits, else loaded and warmed here.
    """
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the service stops its workers itself
    from ik_service.wire.logs import setup_logging

    setup_logging(logging.getLevelName(level))
    state = None
    if os.environ.get(forkserver.ENV) == forkserver.spec(presets, limits, level):
        from ik_service.wire import preloaded  # built by the fork server: shared, warm

        state = preloaded.take(presets, limits, level)
    if state is None:
        state = SolverState(presets, Limits(**limits))
    conn.send_bytes(READY)
    while True:
        try:
            data = conn.recv_bytes()
        except (EOFError, OSError):
            return
        try:
            answer = state.handle(jobs.decode_job(data))
        except Exception as exc:  # a bug in a handler must not kill the worker
            log.error("worker error: %s", traceback.format_exc())
            answer = jobs.Failed(int(Code.FAILURE), f"internal error in the worker: {exc}")
        conn.send_bytes(jobs.encode(answer))


def spawn(
    ctx: Any, index: int, presets: list[str] | None, limits: Limits, level: int
) -> tuple[Any, Connection]:
    """Start worker process ``index`` (daemon) and return it with the service's end of its pipe.

    Args:
        ctx: the multiprocessing context (the fork server's, or ``spawn``: nothing inherited
            from the service process either way).
        index: the worker's number (its process name).
        presets: the preset models it loads.
        limits: the service's limits.
        level: its logging level.
    """
    parent, child = ctx.Pipe(duplex=True)
    process = ctx.Process(
        target=worker_main,
        args=(child, presets, dataclasses.asdict(limits), level),
        name=f"ik-worker-{index}",
        daemon=True,
    )
    process.start()
    child.close()
    return process, parent


__all__ = ["READY", "SolverState", "spawn", "trace_of", "worker_main"]
