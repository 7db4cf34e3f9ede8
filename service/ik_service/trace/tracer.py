"""The tracer: buffers what the service produces and a logger thread sends it to Rerun.

Producers never call rerun. A session loop hands one tick record per tick to the hook that
:meth:`Tracer.row_factory` returns (``Session(on_tick=...)``: a tuple of raw values appended to a
lock-free buffer, see :data:`~ik_service.trace.columns.TICK_FIELDS`); a solve handler calls
:meth:`Tracer.log_solve` once per solve (also a queue append). A single logger thread wakes every
``flush_interval_s``, drains the queues, turns each session's records into columns
(:func:`~ik_service.trace.columns.columns_from_ticks`) and sends them through the session's
:class:`~ik_service.trace.views.SessionView` (solves through a
:class:`~ik_service.trace.views.SolveView`); :mod:`ik_service.trace.blueprints` lays them out.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pinocchio as pin

from ik_service.errors import IKError
from ik_service.models.catalogue import robots_dir
from ik_service.models.robot import RobotModel
from ik_service.solver.types import SolveResult
from ik_service.trace import blueprints
from ik_service.trace.batches import yield_gil
from ik_service.trace.columns import (
    RowBuffer,
    SessionColumns,
    columns_from_ticks,
    group_ticks_by_session,
)
from ik_service.trace.config import TraceConfig
from ik_service.trace.recording import Recording, ensure_package_path, skip_exit_flush
from ik_service.trace.robot import urdf_file_of
from ik_service.trace.scene import log_scene
from ik_service.trace.views import SessionView, SolveView

log = logging.getLogger(__name__)

ModelLookup = Callable[[str], RobotModel]
"""Returns the model of an id (e.g. ``Registry.get``); may raise :class:`IKError`."""


@dataclass
class TraceStats:
    """Counters of a tracer (read them after :meth:`Tracer.flush` for exact values).

    Attributes:
        rows_received: tick records offered (through ``row_factory`` hooks).
        rows_dropped: tick records discarded because the buffer was full.
        rows_logged: rows sent to Rerun.
        solves_logged: solves sent to Rerun.
        flushes: logger-thread flushes that sent something.
        errors: batches that could not be logged (malformed records, SDK errors), plus tick
            records without a header.
        late_rows: rows of a session that had already ended (not logged).
        flush_seconds: total wall time of the flushes [s] (including the interpreter yielded to
            other threads between steps).
        flush_cpu_seconds: total CPU time of the logger thread in the flushes [s].
        files: .rrd files written (run file first).

    """

    rows_received: int = 0
    rows_dropped: int = 0
    rows_logged: int = 0
    solves_logged: int = 0
    flushes: int = 0
    errors: int = 0
    late_rows: int = 0
    flush_seconds: float = 0.0
    flush_cpu_seconds: float = 0.0
    files: list[Path] = field(default_factory=list)


@dataclass
class _Session:
    view: SessionView
    recording: Recording
    own_recording: bool
    last_state: str | None = None
    last_cond: float = math.nan
    rows: int = 0


@dataclass
class _SolveEvent:
    model: str
    request: int | None
    result: SolveResult
    target: pin.SE3 | None


class Tracer:
    """Records solves and session ticks to Rerun (see the module docstring).

    Args:
        config: sinks and timing; ``config.enabled`` must be true.
        models: looks up a model by id, to draw the robot (``Registry.get``). Without it, or for
            an unknown id, the poses and plots are still logged but no robot.

    Use as a context manager, or call :meth:`start` and :meth:`close`.

    """

    def __init__(self, config: TraceConfig, models: ModelLookup | None = None) -> None:
        if not config.enabled:
            raise ValueError(
                "Tracer needs a sink: set save_dir, connect_url or serve in TraceConfig"
            )
        self.config = config
        self._models = models
        self.scene_of: Callable[[str], list[dict[str, Any]]] | None = None
        """``scene_of(model)``: the model's obstacles (wire maps), drawn with each session."""
        self._ticks = RowBuffer(config.buffer_rows)  # tick records (row_factory hooks)
        self._events_lock = threading.Lock()
        self._solves: list[_SolveEvent] = []
        self._ended: list[str] = []
        self._ending: list[str] = []
        self._closed: set[str] = set()
        self._sessions: dict[str, _Session] = {}
        self._solve_views: dict[str, SolveView] = {}
        self._request_counter: dict[str, int] = {}
        self._solver_steps: dict[str, int] = {}
        self._run: Recording | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._flushed = threading.Condition()
        self._flush_generation = 0
        self._in_pass = False
        self._stats = TraceStats()
        self._closers: list[threading.Thread] = []
        self._close_s = 30.0  # what a session's file gets to close (and compact) [s]
        self.run_name = config.resolved_run_name()

    # -- lifecycle ------------------------------------------------------------------------------

    def start(self) -> Tracer:
        """Open the run recording and start the logger thread (idempotent)."""
        if self._thread is not None:
            return self
        ensure_package_path(robots_dir().parent.parent)
        cfg = self.config
        run_file = None
        if cfg.save_dir is not None:
            run_file = Path(cfg.save_dir) / f"{self.run_name}.rrd"
            self._stats.files.append(run_file)
        self._run = Recording(
            cfg.application_id,
            self.run_name,
            file=run_file,
            connect_url=cfg.connect_url,
            serve_ports=(cfg.serve_grpc_port, cfg.serve_web_port) if cfg.serve else None,
        )
        if self._run.web_url:
            log.info("tracing: web viewer at %s", self._run.web_url)
        if run_file is not None:
            log.info("tracing to %s", run_file)
        self._thread = threading.Thread(target=self._loop, name="ik-trace-logger", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout_s: float = 30.0) -> bool:
        """Send what is pending, stop the logger thread and close every recording (idempotent).

        Waits at most about ``timeout_s`` [s]: a sink that cannot take the data in time (a
        viewer that went away mid-run) is given up with a warning, and what it did not take is
        dropped. Returns True when everything closed in time.
        """
        if self._thread is None:
            return True
        deadline = time.monotonic() + timeout_s
        self._close_s = timeout_s
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=timeout_s)
        self._thread = None
        closer = threading.Thread(
            target=self._close_recordings, args=(timeout_s,), name="ik-trace-close", daemon=True
        )
        closer.start()
        closer.join(max(0.0, deadline - time.monotonic()))
        if closer.is_alive():
            log.warning("tracing: the sinks did not finish within %g s; the rest is dropped",
                        timeout_s)  # fmt: skip
            skip_exit_flush()
            return False
        return True

    def _close_recordings(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        for sid in list(self._sessions):
            self._end_session(sid)
        if self._run is not None:
            self._run.close(timeout_s)
            self._run = None
        for closer in self._closers:
            closer.join(max(0.0, deadline - time.monotonic()))

    def __enter__(self) -> Tracer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def web_url(self) -> str | None:
        """URL of the hosted web viewer (with ``serve``), else None."""
        return self._run.web_url if self._run is not None else None

    @property
    def run_file(self) -> Path | None:
        """The run's .rrd file (with ``save_dir``), else None."""
        return self._stats.files[0] if self._stats.files else None

    def stats(self) -> TraceStats:
        """Return a snapshot of the counters."""
        s = self._stats
        return TraceStats(
            rows_received=self._ticks.received,
            rows_dropped=self._ticks.dropped,
            rows_logged=s.rows_logged,
            solves_logged=s.solves_logged,
            flushes=s.flushes,
            errors=s.errors,
            late_rows=s.late_rows,
            flush_seconds=s.flush_seconds,
            flush_cpu_seconds=s.flush_cpu_seconds,
            files=list(s.files),
        )

    # -- producers (any thread; never call rerun) -------------------------------------------------

    def row_factory(self, model_id: str, session_id: str) -> Callable[[tuple[Any, ...]], None]:
        """Return the per-tick hook of a new session (``SessionManager(row_factory=...)``).

        The hook takes one tick record (a tuple, :data:`~ik_service.trace.columns.TICK_FIELDS`;
        ``Session(on_tick=hook)``). Every session shares one buffer (records carry their session's
        header); the hook is the buffer's own ``append``, one call level per tick.
        """
        del model_id, session_id
        return self._ticks.append

    def log_solve(
        self,
        model_id: str,
        request_index: int | None,
        result: SolveResult,
        target: pin.SE3 | None = None,
    ) -> None:
        """Queue one solve for the ``request`` timeline.

        Args:
            model_id: the model solved on.
            request_index: index on the ``request`` timeline (None: the tracer counts per model).
            result: the solve's result; ``result.trace`` is filled when solved with
                ``SolveOptions(record=True)`` (else only the per-request summary is logged).
            target: the target pose, drawn as axes next to the achieved tip pose.

        """
        event = _SolveEvent(
            model_id, request_index, result, target.copy() if target is not None else None
        )
        with self._events_lock:
            self._solves.append(event)

    def end_session(self, session_id: str) -> None:
        """Tell the tracer a session is over (``on_session_closed`` hook of the session manager).

        Its state is dropped and its per-session file closed at the flush after next, so rows
        still buffered are logged first; rows arriving later are counted in ``late_rows``.
        """
        with self._events_lock:
            self._ended.append(session_id)

    def flush(self, timeout_s: float = 10.0) -> bool:
        """Wake the logger thread and wait until it has sent everything queued so far.

        Returns:
            True if a flush completed within ``timeout_s``.

        """
        if self._thread is None:
            return False
        with self._flushed:
            # A pass already running may have drained the queues before this call: wait for it
            # and for the next one; an idle thread needs one pass.
            target = self._flush_generation + (2 if self._in_pass else 1)
            self._wake.set()
            return self._flushed.wait_for(
                lambda: self._flush_generation >= target, timeout=timeout_s
            )

    # -- logger thread --------------------------------------------------------------------------

    def _loop(self) -> None:
        interval = self.config.logger_period_s
        while True:
            self._wake.wait(timeout=interval)
            with self._flushed:
                self._wake.clear()
                self._in_pass = True
            stopping = self._stop.is_set()
            try:
                self._flush_once()
            except Exception:  # the logger thread must outlive any SDK or sink failure
                self._stats.errors += 1
                log.exception("tracing: flush failed")
            finally:
                with self._flushed:
                    self._in_pass = False
                    self._flush_generation += 1
                    self._flushed.notify_all()
            if stopping:
                return

    def _flush_once(self) -> None:
        start, cpu = time.perf_counter(), time.thread_time()
        ticks = self._ticks.drain()
        with self._events_lock:
            solves, self._solves = self._solves, []
            ended, self._ended = self._ended, []
        if not ticks and not solves and not ended and not self._ending:
            return
        new_tabs: set[Recording] = set()
        by_session, bad = group_ticks_by_session(ticks)
        if bad:
            self._stats.errors += 1
            log.warning("tracing: %d tick records without a session header skipped", bad)
        for sid, batch in by_session.items():
            if sid in self._closed:
                self._stats.late_rows += len(batch)
                continue
            try:
                self._log_ticks(sid, batch, new_tabs)
            except Exception as exc:  # a bad batch must not stop the logger thread
                self._stats.errors += 1
                log.warning("tracing: cannot log %d rows of session %s: %s", len(batch), sid, exc)
        for ev in solves:
            try:
                self._log_solve(ev, new_tabs)
            except Exception as exc:
                self._stats.errors += 1
                log.warning("tracing: cannot log a solve on %s: %s", ev.model, exc)
        for rec in new_tabs:
            self._send_blueprint(rec)
        # A session's last rows may still be in the buffer when its end is announced (the drain
        # above can run between the session's last append and its end_session): close it one
        # flush later, after draining once more.
        for sid in self._ending:
            self._end_session(sid)
            self._closed.add(sid)
        self._ending = ended
        self._stats.flushes += 1
        self._stats.flush_seconds += time.perf_counter() - start
        self._stats.flush_cpu_seconds += time.thread_time() - cpu

    def _robot(self, model_id: str) -> RobotModel | None:
        if self._models is None:
            return None
        try:
            return self._models(model_id)
        except IKError:
            return None

    def _log_ticks(
        self, sid: str, records: list[tuple[Any, ...]], new_tabs: set[Recording]
    ) -> None:
        state = self._sessions.get(sid)
        previous = state.last_state if state else None
        cols = columns_from_ticks(records, previous, state.last_cond if state else math.nan)
        yield_gil()
        if state is None:
            state = self._open_session(cols)
            new_tabs.add(state.recording)
        state.view.send(cols)
        state.last_state = cols.last_state or state.last_state
        state.last_cond = float(cols.cond[-1])
        state.rows += len(cols)
        self._stats.rows_logged += len(cols)

    def _open_session(self, cols: SessionColumns) -> _Session:
        assert self._run is not None
        cfg = self.config
        if cfg.per_session and cfg.save_dir is not None:
            path = Path(cfg.save_dir) / f"session-{cols.session}.rrd"
            self._stats.files.append(path)
            rec = Recording(
                cfg.application_id,
                f"{self.run_name}-{cols.session}",
                file=path,
                connect_url=cfg.connect_url,
            )
            own = True
        else:
            rec, own = self._run, False
        robot = self._robot(cols.model)
        if robot is not None and robot.joint_names != cols.joint_names:
            log.warning(
                "tracing: session %s joints differ from model %s; no robot drawn",
                cols.session,
                cols.model,
            )
            robot = None
        view = SessionView(
            rec.rec,
            cols.session,
            robot,
            urdf_file_of(robot) if robot else None,
            cols.joint_names,
            robot_rate_hz=cfg.robot_rate_hz,
        )
        if self.scene_of is not None:
            log_scene(rec.rec, view.root, view.robot.root_frame, self.scene_of(cols.model))
        state = _Session(view, rec, own)
        self._sessions[cols.session] = state
        return state

    def _end_session(self, sid: str) -> None:
        """Send the session's final layout, then close its own file (if it has one).

        The layout is framed on its path with steady-state scales; the file closes and is
        compacted on a thread of its own (off the logger thread).
        """
        state = self._sessions.get(sid)
        if state is None:
            return
        self._send_blueprint(state.recording)
        del self._sessions[sid]
        if state.own_recording:
            closer = threading.Thread(target=state.recording.close, args=(self._close_s,),
                                      daemon=True, name=f"ik-trace-close-{sid}")  # fmt: skip
            closer.start()
            self._closers.append(closer)

    def _log_solve(self, ev: _SolveEvent, new_tabs: set[Recording]) -> None:
        assert self._run is not None
        view = self._solve_views.get(ev.model)
        if view is None:
            robot = self._robot(ev.model)
            if robot is None:
                log.warning("tracing: solve on unknown model %s not logged", ev.model)
                self._stats.errors += 1
                return
            view = self._solve_views[ev.model] = SolveView(
                self._run.rec, robot, urdf_file_of(robot)
            )
            new_tabs.add(self._run)
        request = ev.request if ev.request is not None else self._request_counter.get(ev.model, 0)
        self._request_counter[ev.model] = request + 1
        first = self._solver_steps.get(ev.model, 0)
        self._solver_steps[ev.model] = first + view.send(request, first, ev.result, ev.target)
        self._stats.solves_logged += 1

    def _send_blueprint(self, rec: Recording) -> None:
        tabs = [
            blueprints.session_tab(s.view) for s in self._sessions.values() if s.recording is rec
        ]
        has_sessions = bool(tabs)
        if rec is self._run:
            tabs += [blueprints.solve_tab(v) for v in self._solve_views.values()]
        if tabs:
            rec.send_blueprint(
                blueprints.layout(tabs, "tick" if has_sessions else "solver_iteration")
            )


def tracer_from_config(config: TraceConfig, models: ModelLookup | None = None) -> Tracer | None:
    """Return a started tracer, or None when ``config`` has no sink (tracing off)."""
    if not config.enabled:
        return None
    return Tracer(config, models).start()
