"""Registered models: register, replace and unregister, the data directory, other instances.

A registration is checked on the query's thread (the schema), then done on the registrar's thread
(:mod:`ik_service.wire.registrar`), never on a zenoh callback: the URDF's structure is checked,
the model is built once in a capped child process (:mod:`ik_service.wire.builder`), then here
with its kinematics checks; the record is stored (atomically, :mod:`ik_service.wire.store`)
before anything serves the model, then the workers, the fast path and the queryables get it.
Identical content again is answered as before; other content under a used id is
``MODEL_EXISTS`` unless the request says ``replace: true``; presets are read-only.

At start the data directory's models are built (:meth:`Registrations.load_stored`), those of
the instances already running taken (:meth:`Registrations.sync_from_peers`, over
:mod:`ik_service.wire.definitions`), then the models from files (``--urdf``, ``[[models]]``:
:meth:`Registrations.install_files`): every registration, wherever it came from, passes the same
checks.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any, Protocol

import zenoh
from ik_contract.codes import Code

from ik_service.errors import Busy, IKError, ModelExists, ModelNotFound, ModelReadOnly, TooLarge
from ik_service.models import Registry, RobotModel, check_model_id
from ik_service.models.urdf import check_urdf_text
from ik_service.wire import builder, codec, definitions, handlers, jobs, queries
from ik_service.wire.config import Limits, ModelFile
from ik_service.wire.model_files import registration_of
from ik_service.wire.pool import WorkerPool
from ik_service.wire.records import BuildCaps, Record, Registration, newest
from ik_service.wire.registrar import Registrar
from ik_service.wire.store import Store, StoreError
from ik_service.wire.worker import SolverState

log = logging.getLogger("ik_service.wire.registrations")


class Host(Protocol):
    """What a registration needs from the service that serves the models."""

    zid: str
    serving: bool
    """True once the models' queryables are declared at start.

    Models registered later are declared at once.
    """

    def declare_model(self, robot: RobotModel) -> None:
        """Declare a model's queryables."""

    def undeclare_model(self, model: str) -> None:
        """Withdraw a model's queryables."""

    def retire_model(self, model: str, reason: str) -> int:
        """Forget cached replies of a model and close its sessions; how many were closed."""


class Registrations:
    """The registered models of one service instance (see the module docstring)."""

    def __init__(
        self,
        registry: Registry,
        store: Store,
        pool: WorkerPool,
        local: SolverState | None,
        limits: Limits,
        host: Host,
    ) -> None:
        self.registry, self.store, self.pool, self.local = registry, store, pool, local
        self.limits, self.host = limits, host
        self.presets = frozenset(registry.ids())
        self.registrar = Registrar()
        self.loaded: list[tuple[str, Registration]] = []
        """The data directory's models built at start (the workers get them once started)."""

    # -- queries (zenoh callbacks) ---------------------------------------------------------------

    def on_register(self, query: zenoh.Query, model: str) -> None:
        """Check the request here; build the model on the registrar's thread."""
        request = queries.request(query, "register_request", self.limits.max_payload_bytes)
        if request is not None:
            self._submit(query, request, lambda: self._register(query, model, request))

    def on_unregister(self, query: zenoh.Query, model: str) -> None:
        """Check the request here; remove the model on the registrar's thread, in order."""
        request = queries.request(query, "unregister_request", self.limits.max_payload_bytes)
        if request is not None:
            self._submit(query, request, lambda: self._unregister(query, model, request))

    def on_definition(self, query: zenoh.Query, key: str) -> None:
        """Answer ``svc/definition`` (see :func:`ik_service.wire.definitions.answer`)."""
        request = queries.request(
            query, "definition_request", self.limits.max_payload_bytes, allow_empty=True
        )
        if request is not None:
            definitions.answer(
                query, key, request, self.store, self.registry, self.presets, self.host.zid
            )

    def _submit(self, query: zenoh.Query, request: dict[str, Any], job: Callable[[], None]) -> None:
        rid = request.get("request_id")

        def refuse(why: str) -> None:
            queries.reply(query, codec.error_body(rid, Busy(why)))

        if not self.registrar.submit(
            job, lambda: refuse("the service is shutting down; retry on another instance")
        ):
            refuse("registrations are queued up; retry in a few seconds")

    # -- on the registrar's thread ---------------------------------------------------------------

    def _register(self, query: zenoh.Query, model: str, request: dict[str, Any]) -> None:
        """Register a model; identical content again is answered as before."""
        rid = request.get("request_id")
        try:
            reg = Registration.of(request)
            check_model_id(model)
            replace = bool(request.get("replace", False))
            if model in self.presets:
                if replace:
                    raise ModelReadOnly(model, "replaced")
                raise ModelExists(model, "it is a preset of this instance; choose another id")
            held = self.store.get(model)
            if model in self.registry and held is not None and held.sha256 == reg.sha256:
                log.info("model registered again, same content", extra={"model": model})
                queries.reply(query, handlers.info(self.registry.get(model), rid, self.host.zid))
                return
            if model in self.registry and not replace:
                raise ModelExists(
                    model,
                    "with other content; send replace: true to replace it (its sessions are "
                    "closed), or unregister it first",
                )
            replacing = model in self.registry
            robot = self.install(model, reg)
            log.info(
                "model replaced" if replacing else "model registered",
                extra={"model": model, "joints": robot.n, "sha256": reg.sha256},
            )
            queries.reply(query, handlers.info(robot, rid, self.host.zid))
        except IKError as exc:
            queries.reply(query, codec.error_body(rid, exc))
        except StoreError as exc:
            log.error("model not registered", extra={"model": model, "reason": str(exc)})
            queries.reply(
                query, codec.body(rid, Code.FAILURE, f"{exc}; the model is not registered")
            )

    def _unregister(self, query: zenoh.Query, model: str, request: dict[str, Any]) -> None:
        """Unregister a model: see :meth:`uninstall`."""
        rid = request.get("request_id")
        try:
            if model in self.presets:
                raise ModelReadOnly(model, "unregistered")
            if model not in self.registry:
                raise ModelNotFound(
                    model, [m for m in self.registry.ids() if m not in self.presets]
                )
            closed = self.uninstall(model)
            log.info("model unregistered", extra={"model": model, "sessions_closed": closed})
            body = codec.body(
                rid, Code.SUCCESS, "", model=model, sessions_closed=closed, service=self.host.zid
            )
            queries.reply(query, body)
        except IKError as exc:
            queries.reply(query, codec.error_body(rid, exc))
        except StoreError as exc:
            log.error("model not unregistered", extra={"model": model, "reason": str(exc)})
            message = f"{exc}; the model is still registered"
            queries.reply(query, codec.body(rid, Code.FAILURE, message))

    # -- building, installing, removing ----------------------------------------------------------

    def build(self, model: str, reg: Registration, probe: bool) -> RobotModel:
        """Validate a registration and build its model; nothing is changed (any thread but zenoh's).

        The checks of a register request, whatever the registration came from (a request, the
        data directory, another instance): the schema, the id, the URDF's structure, the model
        count, then (``probe``) a build in the capped child process, and the in-process build
        with its kinematics checks.

        Raises:
            IKError: InvalidModel, TooLarge, MalformedRequest, JointNotFound, FrameNotFound, ...
        """
        self._precheck(model, reg)
        if model not in self.registry and len(self.registry) >= self.limits.max_models:
            raise TooLarge("model count", len(self.registry) + 1, self.limits.max_models)
        if probe:
            builder.probe(model, reg.request(), self.limits)
        return handlers.register(Registry(), model, reg.request(), self.limits)

    def _precheck(self, model: str, reg: Registration) -> None:
        check_model_id(model)
        codec.check({"v": codec.VERSION, **reg.request()}, "register_request")
        check_urdf_text(reg.urdf, self.limits.urdf(), reg.lock)

    def _probe_all(self, items: list[tuple[str, Registration]]) -> dict[str, IKError | None]:
        """The in-process checks and the capped child build of many models (one child for all).

        Returns:
            Per model id: the error that refuses it, or None when it passed.
        """
        out: dict[str, IKError | None] = {}
        passed: list[tuple[str, dict[str, Any]]] = []
        for model, reg in items:
            try:
                self._precheck(model, reg)
            except IKError as exc:
                out[model] = exc
                continue
            passed.append((model, reg.request()))
        for (model, _), res in zip(passed, builder.probe_many(passed, self.limits), strict=True):
            out[model] = res if isinstance(res, IKError) else None
        return out

    def install(
        self, model: str, reg: Registration, stamp_ns: int | None = None, probe: bool = True
    ) -> RobotModel:
        """Build (with the capped child first unless ``probe`` is False), store, serve a model.

        The record is written (atomically) before anything serves the model, so a registration
        answered SUCCESS survives a crash. Replacing: the workers and the fast path drop the old
        model and its sessions are closed (``model_replaced``).

        Raises:
            IKError: from :meth:`build`.
            StoreError: the record could not be written (nothing changed).
        """
        robot = self.build(model, reg, probe)
        replacing = model in self.registry
        stamp = time.time_ns() if stamp_ns is None else stamp_ns
        self.store.put(Record(model, stamp, reg, BuildCaps.of(self.limits)))
        if replacing:
            self._retire(model, "model_replaced")
        self.registry.add(robot, replace=True)
        self.pool.register(jobs.RegisterJob.of(model, reg))
        if self.local is not None:
            try:
                self.local.warm(model)  # before the queryables: fast from the first query
            except Exception:
                log.exception("fast path: cannot warm %s; its solves go to the workers", model)
        if self.host.serving and not replacing:
            self.host.declare_model(robot)
        return robot

    def uninstall(self, model: str, stamp_ns: int | None = None) -> int:
        """Store that a model was unregistered, then stop serving it; how many sessions closed.

        Raises:
            StoreError: the record could not be written (nothing changed).
        """
        stamp = time.time_ns() if stamp_ns is None else stamp_ns
        self.store.put(Record(model, stamp))
        self.host.undeclare_model(model)
        self.registry.remove(model)
        return self._retire(model, "model_unregistered")

    def _retire(self, model: str, reason: str) -> int:
        self.pool.unregister(model)
        if self.local is not None:
            self.local.solvers.pop(model, None)
            self.local.failed.pop(model, None)
        return self.host.retire_model(model, reason)

    # -- at start --------------------------------------------------------------------------------

    def load_stored(self, stored: list[Record]) -> None:
        """Build the data directory's models (while the workers start).

        A record that proves the model passed the capped child build on this instance, under caps
        no looser than today's, skips the child (the hash shows the content is what was built);
        every other check of :meth:`build` runs. Records without that proof, and a model that a
        previous run was building when it died (``Store.suspect``), pass the child build first
        (one child for all of them). A model that fails is logged and not served.
        """
        t0 = time.perf_counter()
        todo: list[tuple[str, Registration]] = []
        unproven: list[tuple[str, Registration]] = []
        for rec in stored:
            if rec.registration is None:
                continue
            if rec.model in self.presets:
                log.error("stored model skipped: its id is a preset", extra={"model": rec.model})
                continue
            todo.append((rec.model, rec.registration))
            caps = rec.checked
            if caps is None or not caps.within(self.limits) or rec.model == self.store.suspect:
                unproven.append((rec.model, rec.registration))
        refused = self._probe_all(unproven) if unproven else {}
        for model, reg in todo:
            self.store.mark_loading(model)
            try:
                error = refused.get(model)
                if error is not None:
                    raise error
                robot = self.build(model, reg, probe=False)
            except IKError as exc:
                log.error(
                    "stored model skipped, not served",
                    extra={"model": model, "reason": exc.message},
                )
                continue
            finally:
                self.store.mark_loading(None)
            self.registry.add(robot)
            self.loaded.append((model, reg))
            log.info("stored model loaded", extra={"model": model, "child_build": model in refused})
        if stored:
            loaded = [m for m, _ in self.loaded]
            log.info(
                "data dir read",
                extra={
                    "records": len(stored),
                    "loaded": loaded,
                    "seconds": round(time.perf_counter() - t0, 3),
                },
            )

    def install_files(self, files: list[ModelFile]) -> None:
        """Register the models from files (start-up, on the starting thread, before the token).

        Each goes through :meth:`install` (the capped child build included) unless the data
        directory already holds the same content under its id; other content is replaced (the
        file is the configuration).

        Raises:
            IKError: a model that cannot be read or registered (the message names its file);
                the service does not start.
            StoreError: its record could not be written.
        """
        for mf in files:
            try:
                if mf.id in self.presets:
                    raise ModelExists(mf.id, "it is a preset of this instance; give the file an id")
                reg = registration_of(mf, self.limits)
                held = self.store.get(mf.id)
                if mf.id in self.registry and held is not None and held.sha256 == reg.sha256:
                    log.info("model from file unchanged", extra={"model": mf.id, "file": mf.urdf})
                    continue
                robot = self.install(mf.id, reg)
            except IKError as exc:
                raise type(exc).relayed(f"model '{mf.id}' from {mf.urdf}: {exc.message}") from exc
            log.info(
                "model from file registered",
                extra={"model": mf.id, "file": mf.urdf, "joints": robot.joint_names},
            )

    def sync_from_peers(self, session: zenoh.Session) -> None:
        """Take the models of the instances already running (start-up; before the token).

        Per model id the newest record among this instance's and theirs wins. Every registration
        taken from them passes the capped child build (one child process for all, see
        :func:`builder.probe_many`) and then :meth:`install`; an unregistration is applied and
        stored too.
        """
        t0 = time.perf_counter()
        seen, remote = definitions.fetch(session, self.limits.max_payload_bytes)
        if not seen:
            return
        mine = {r.model: r for r in self.store.records()}
        changes = []
        for model, rec in sorted(newest([*mine.values(), *remote]).items()):
            held = mine.get(model)
            if held is rec or (held is not None and held.sha256 == rec.sha256):
                continue
            if model in self.presets:
                log.warning(
                    "model of another instance skipped: a preset here", extra={"model": model}
                )
                continue
            changes.append(rec)
        refused = self._probe_all(
            [(r.model, r.registration) for r in changes if r.registration is not None]
        )
        taken = []
        for rec in changes:
            try:
                if rec.registration is not None:
                    error = refused.get(rec.model)
                    if error is not None:
                        raise error
                    self.install(rec.model, rec.registration, rec.stamp_ns, probe=False)
                elif rec.model in self.registry:
                    self.uninstall(rec.model, rec.stamp_ns)
                else:
                    self.store.put(rec)
            except (IKError, StoreError) as exc:
                log.error(
                    "model of another instance skipped",
                    extra={"model": rec.model, "reason": getattr(exc, "message", str(exc))},
                )
                continue
            taken.append(rec.model)
        log.info(
            "models taken from other instances",
            extra={
                "services": seen,
                "changed": taken,
                "seconds": round(time.perf_counter() - t0, 3),
            },
        )


__all__ = ["Host", "Registrations"]
