"""``IKClient``: the Python client of the IK service (zenoh + msgpack; no service code).

::

    from ik_client import IKClient

    with IKClient() as ik:                      # connects to tcp/127.0.0.1:7447
        print([m.model for m in ik.models()])
        r = ik.solve("panda", [0.4, 0.1, 0.5], [1, 0, 0, 0])  # quaternion x y z w
        print(r.success, r.solution)

Each query goes with zenoh's default target (BEST_MATCHING): when several service instances serve
a model, their queryables are declared ``complete`` and exactly one instance gets the query; the
client takes the first reply in any case, so a query yields exactly one answer.

A query without a reply raises :class:`~ik_client.errors.NoServiceError`,
:class:`~ik_client.errors.ServiceTimeoutError` or :class:`~ik_client.errors.AccessDeniedError`,
and a session that cannot be opened :class:`~ik_client.errors.ConnectError`
(:mod:`ik_client.diagnose` tells which).

The client tells the service who it is and how long it waits, so the service can share its
workers fairly and drop work nobody waits for: every query carries the session's zenoh id as
``source_info``, the session holds the liveliness token ``<prefix>/alive/client/<zid>`` (when it
vanishes, the service cancels the client's waiting work), and a solve carries ``deadline_ms``
(most of the transport timeout).

``<prefix>`` is :data:`ik_contract.keys.PREFIX`; :mod:`ik_contract.keys` builds every key.
"""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Iterable, Sequence
from typing import Any

import zenoh
from ik_contract import keys
from ik_contract.zconfig import DEFAULT_ENDPOINT, ZenohOptions

from ik_client import sharding, transport
from ik_client.diagnose import alive_services, connect_error, no_reply_error
from ik_client.errors import (
    CODES,
    AccessDeniedError,
    ConfigError,
    NoServiceError,
    ProtocolError,
    error_for,
)
from ik_client.tasks import TaskSolves
from ik_client.types import (
    FKResult,
    ModelInfo,
    Pose,
    SolveResult,
    Unregistered,
    as_joints,
    as_pose,
    solve_options,
)

DEADLINE_SHARE = 0.9
"""A solve's ``deadline_ms``: this share of its transport timeout (the reply must get back)."""


def _deadline_ms(timeout_s: float, timeout_ms: float | None) -> float:
    """A solve's ``deadline_ms``: most of the transport timeout, never below the time budget."""
    return max(float(timeout_ms or 5.0), round(timeout_s * 1000.0 * DEADLINE_SHARE, 3))


class IKClient(TaskSolves):
    """A zenoh session talking to IK service instances (a context manager).

    Args:
        connect: endpoints to connect to (default ``tcp/127.0.0.1:7447`` unless a config file is
            given).
        mode: zenoh mode (``peer``, or ``client`` to go through a router); default: the config
            file's, else ``peer``.
        listen: endpoints to listen on (none by default).
        config: zenoh json5 configuration file.
        cfg: ``KEY:VALUE`` zenoh config overrides.
        multicast_scouting: enable multicast scouting (off by default).
        options: a ready :class:`~ik_contract.zconfig.ZenohOptions` (overrides the above).
        timeout: default query timeout [s] for info/fk/register; solves add their time budget.
    """

    def __init__(
        self,
        connect: Sequence[str] | str | None = None,
        *,
        mode: str | None = None,
        listen: Sequence[str] = (),
        config: str | None = None,
        cfg: Sequence[str] = (),
        multicast_scouting: bool = False,
        options: ZenohOptions | None = None,
        timeout: float = 5.0,
    ) -> None:
        if options is None:
            if isinstance(connect, str):
                connect = [connect]
            endpoints = (
                list(connect) if connect is not None else ([] if config else [DEFAULT_ENDPOINT])
            )
            if mode is None and not config:
                mode = "peer"
            options = ZenohOptions(
                config, mode, endpoints, list(listen), multicast_scouting, list(cfg)
            )
        self.options = options
        self.timeout = timeout
        self.session: zenoh.Session | None = None
        self._ids = itertools.count(1)
        self._prefix = f"{os.getpid()}-"
        self._queriers: transport.Queriers | None = None
        self._info: dict[str, ModelInfo] = {}
        self._token: Any = None
        self.last_shares: dict[str, int] = {}
        """Targets per instance zid of the last spread batch (:meth:`solve_stream`)."""

    # -- life cycle ------------------------------------------------------------------------------

    def open(self, wait_s: float = 2.0) -> IKClient:
        """Open the zenoh session and wait (up to ``wait_s``) until a service is visible.

        Raises:
            ConfigError: the zenoh configuration is not usable (an endpoint without its
                protocol, such as ``127.0.0.1:7447`` for ``tcp/127.0.0.1:7447``; an unreadable
                config file; a bad ``cfg`` value).
            ConnectError: zenoh could not open the session (nothing listens, e.g. no router in
                ``mode="client"``, or the link was refused, e.g. a client certificate the router
                does not accept).
        """
        if self.session is None:
            try:
                conf = self.options.to_config()
            except ValueError as exc:
                raise ConfigError(str(exc)) from exc
            try:
                self.session = zenoh.open(conf)
            except zenoh.ZError as exc:
                raise connect_error(conf, exc) from exc
            with transport.zenoh_errors("declare the client's liveliness token"):
                self._token = self.session.liveliness().declare_token(
                    keys.client_alive(str(self.session.zid()))
                )
            where = ", ".join(self.options.connect) or "the configured endpoints"
            self._queriers = transport.Queriers(self.session, where)
            deadline = time.monotonic() + wait_s
            while time.monotonic() < deadline and not self.services(timeout=0.2):
                time.sleep(0.02)
        return self

    def close(self) -> None:
        """Close the zenoh session."""
        if self._queriers is not None:
            self._queriers.close()
            self._queriers = None
        self._token = None
        if self.session is not None:
            self.session.close()
            self.session = None

    def __enter__(self) -> IKClient:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- low level -------------------------------------------------------------------------------

    def _z(self) -> zenoh.Session:
        if self.session is None:
            self.open()
        assert self.session is not None
        return self.session

    def services(self, timeout: float = 1.0) -> list[str]:
        """Zenoh ids of the service instances alive (their liveliness tokens)."""
        with transport.zenoh_errors("list the service instances"):
            return alive_services(self._z(), timeout)

    def request(
        self, key: str, body: dict[str, Any], timeout: float | None = None
    ) -> dict[str, Any]:
        """Send one request and return the first reply map (raises the typed error unless SUCCESS).

        Args:
            key: full key expression, e.g. ``ik_contract.keys.svc("panda", "solve")``.
            body: request fields (``v`` and ``request_id`` are added when missing).
            timeout: [s] (default: the client's).

        Raises:
            NoServiceError: nothing serves the key (no queryable, or no service at all).
            AccessDeniedError: the query ended at once without a reply although a service is alive
                and serves the key (how zenoh reports an ACL denial).
            ServiceTimeoutError: a service is there but did not answer within the timeout.
            ProtocolError: the reply could not be decoded or was a ``reply_err``.
            ServiceError: (a subclass per code) the service answered with an error code.
        """
        return transport.succeeded(self.request_raw(key, body, timeout))

    def request_raw(
        self, key: str, body: dict[str, Any], timeout: float | None = None
    ) -> dict[str, Any]:
        """As :meth:`request`, but return the reply map whatever its code."""
        timeout = float(self.timeout if timeout is None else timeout)
        payload = transport.envelope(body, f"{self._prefix}{next(self._ids)}")
        self._z()
        assert self._queriers is not None
        return self._queriers.ask(key, payload, timeout)

    # -- API -------------------------------------------------------------------------------------

    def models(self, timeout: float = 2.0) -> list[ModelInfo]:
        """Every model served (one entry per model id, even when several instances serve it).

        Raises:
            NoServiceError: no service is alive.
            AccessDeniedError: services are alive and declare info queryables, but the listing
                ended at once with no reply (an ACL denial).
        """
        key = keys.svc("*", "info")
        t0 = time.monotonic()
        found: dict[str, ModelInfo] = {}
        with transport.zenoh_errors(f"query {key}"):
            replies = self._z().get(
                key,
                payload=transport.envelope({}),
                encoding=transport.ENCODING,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=timeout,
            )
            for reply in replies:
                try:  # a zenoh timeout, a rejected request, or a bad reply: not a model
                    r = transport.decode_reply(key, reply)
                except ProtocolError:
                    continue
                if r.get("error_code") == CODES["SUCCESS"] and r.get("model") not in found:
                    found[r["model"]] = ModelInfo.from_wire(r)
        if not found:
            where = self._queriers.where if self._queriers is not None else "the endpoints"
            with transport.zenoh_errors(f"query {key}"):
                err = no_reply_error(self._z(), key, time.monotonic() - t0, timeout, where=where)
            if isinstance(err, AccessDeniedError):
                raise err
            if isinstance(err, NoServiceError) and not self.services(min(1.0, timeout)):
                raise err
        self._info.update(found)
        return [found[k] for k in sorted(found)]

    def describe(self, model: str, timeout: float | None = None) -> ModelInfo:
        """A model's joints, limits, tips and frames."""
        info = ModelInfo.from_wire(self.request(keys.svc(model, "info"), {}, timeout))
        self._info[model] = info
        return info

    def _names(self, model: str) -> list[str]:
        if model not in self._info:
            self.describe(model)
        return self._info[model].joint_names

    def fk(
        self, model: str, joints: Any, tip: str | None = None, timeout: float | None = None
    ) -> FKResult:
        """World pose of a tip.

        Args:
            model: model id.
            joints: ``{name: value}``, a wire ``{name, position}`` map, or values in model order.
            tip: tip frame (default: the model's default tip).
            timeout: [s].
        """
        names = None if isinstance(joints, dict) else self._names(model)
        body: dict[str, Any] = {"joints": as_joints(joints, names)}
        if tip is not None:
            body["tip"] = tip
        r = self.request(keys.svc(model, "fk"), body, timeout)
        return FKResult(Pose.from_wire(r["pose"]), r["tip"])

    def _seed(self, model: str, seed: Any) -> dict[str, Any]:
        """The ``seed`` field of a solve request (none when ``seed`` is None)."""
        if seed is None:
            return {}
        names = None if isinstance(seed, dict) else self._names(model)
        return {"seed": as_joints(seed, names)}

    def solve(
        self,
        model: str,
        position: Sequence[float] | Pose,
        orientation: Sequence[float] | None = None,
        *,
        seed: Any = None,
        tip: str | None = None,
        timeout_ms: float | None = None,
        tolerance: Any = None,
        weights: Any = None,
        mode: str | None = None,
        rng_seed: int | None = None,
        max_iterations: int | None = None,
        max_restarts: int | None = None,
        timeout: float | None = None,
        axes: dict[str, Any] | None = None,
        posture: Any = None,
        posture_weight: float | None = None,
    ) -> SolveResult:
        """Solve IK for one target.

        Args:
            model: model id.
            position: ``[x, y, z]`` [m] (or a :class:`Pose`, then leave ``orientation`` out).
            orientation: unit quaternion ``[qx, qy, qz, qw]`` (x y z w: the identity is
                ``[0, 0, 0, 1]``).
            seed: start configuration (``{name: value}`` or values in model order).
            tip: tip frame.
            timeout_ms: solver time budget [ms].
            tolerance: ``(position [m], rotation [rad])`` or ``{"position", "rotation"}``.
            weights: ``(position, orientation)`` or ``{"position", "orientation"}``.
            mode: ``speed`` or ``distance``.
            rng_seed: seed of the random restarts.
            max_iterations: iterations per attempt.
            max_restarts: starts after the first (the seed); the search ends when they are
                tried (``NO_IK_SOLUTION`` if none converged) or the budget runs out first
                (``TIMED_OUT``).
            timeout: transport timeout [s] (default: client timeout + the time budget); the
                service is told to give up at most of it (``deadline_ms``).
            axes: per-axis tolerance bounds (:func:`ik_client.tasks.axes`), or None.
            posture: preferred joint values (``{name: value}`` or model order), or None.
            posture_weight: the posture's weight (default: the service's).

        Returns:
            The result; ``success`` is False (with the best approximation) for NO_IK_SOLUTION and
            TIMED_OUT. Request errors raise the typed :class:`~ik_client.errors.ServiceError`.
        """
        target = as_pose(position if orientation is None else (position, orientation))
        body = self._seed(model, seed) | solve_options(
            tolerance, weights, tip=tip, timeout_ms=timeout_ms, mode=mode, rng_seed=rng_seed,
            max_iterations=max_iterations, max_restarts=max_restarts,
        )  # fmt: skip
        body |= self._task_fields(model, body, axes, posture, posture_weight)
        body["target"] = target
        return self._solve_one(model, body, timeout, timeout_ms)

    def _solve_one(
        self, model: str, body: dict[str, Any], timeout: float | None, timeout_ms: float | None
    ) -> SolveResult:
        if timeout is None:
            timeout = self.timeout + (timeout_ms or 5.0) / 1000.0
        body["deadline_ms"] = _deadline_ms(timeout, timeout_ms)
        r = self.request_raw(keys.svc(model, "solve"), body, timeout)
        if r["error_code"] in (CODES["SUCCESS"], CODES["NO_IK_SOLUTION"], CODES["TIMED_OUT"]):
            return SolveResult.from_wire(r)
        raise error_for(r)

    def solve_batch(
        self,
        model: str,
        targets: Iterable[Any],
        *,
        spread: bool | None = None,
        chunk: int = sharding.CHUNK,
        in_flight: int | None = None,
        timeout: float | None = None,
        **options: Any,
    ) -> list[SolveResult]:
        """Solve many targets; results in the order of ``targets``.

        Args:
            model: model id.
            targets: each a :class:`Pose`, ``(position, orientation)`` or a wire pose map.
            spread: cut the batch into chunks spread over every live instance (as
                :meth:`solve_stream`, with ``chunk`` and ``in_flight``); None: when it is more
                than one chunk. Otherwise one request on the shared key (zenoh picks the
                instance). :attr:`last_shares` then holds each instance's share.
            timeout: transport timeout [s] of the request (of each chunk when spread; default
                scales with the targets and the time budget); the service gets most of it as
                ``deadline_ms``: targets it could not start by then come back TIMED_OUT.
            options: ``seed``, ``tip``, ``timeout_ms``, ``tolerance``, ``weights``, ``mode``,
                ``rng_seed``, ``max_iterations``, ``max_restarts``, ``axes``, ``posture``,
                ``posture_weight``: as :meth:`solve`, for every target.

        Returns:
            One result per target; an invalid target gives a result with its error code.
        """
        wire = [as_pose(t) for t in targets]
        if spread or (spread is None and len(wire) > chunk):
            return list(self.solve_stream(model, wire, chunk=chunk, in_flight=in_flight,
                                          window=len(wire) // chunk + 1, timeout=timeout,
                                          **options))  # fmt: skip
        body = self._solve_body(model, options)
        body["targets"] = wire
        if timeout is None:
            timeout = self.timeout + len(wire) * (options.get("timeout_ms") or 5.0) / 1000.0
        body["deadline_ms"] = _deadline_ms(timeout, options.get("timeout_ms"))
        r = self.request(keys.svc(model, "solve"), body, timeout)
        return [SolveResult.from_wire(x) for x in r["results"]]

    def solve_stream(
        self,
        model: str,
        targets: Iterable[Any],
        *,
        chunk: int = sharding.CHUNK,
        in_flight: int | None = None,
        window: int | None = None,
        timeout: float | None = None,
        **options: Any,
    ) -> sharding.Shards:
        """Solve an iterable of targets of any length across every live instance, lazily.

        Chunks of ``chunk`` targets, each one request to one instance's own key, pulled by
        ``in_flight`` slots per instance (default: twice its workers plus two); at most ``window``
        chunks held (default: four times the slots), so memory stays bounded
        (:mod:`ik_client.sharding`). ``timeout`` [s] is
        per chunk (an instance silent that long takes no more); ``options`` as
        :meth:`solve_batch`.

        Returns:
            An iterable of :class:`SolveResult` in the order of ``targets``, with ``shares``
            (targets per instance zid), ``count`` and ``solved`` as it goes.
        """
        body = self._solve_body(model, options)
        if timeout is None:
            timeout = self.timeout + chunk * (options.get("timeout_ms") or 5.0) / 1000.0
        body["deadline_ms"] = _deadline_ms(timeout, options.get("timeout_ms"))
        shards = sharding.Shards(
            self._z(), model, targets, body,
            lambda b: transport.envelope(b, f"{self._prefix}{next(self._ids)}"),
            chunk=chunk, in_flight=in_flight, window=window, chunk_timeout=timeout,
            wait_s=self.timeout,
        )  # fmt: skip
        self.last_shares = shards.shares
        return shards

    def _solve_body(self, model: str, options: dict[str, Any]) -> dict[str, Any]:
        """The request fields of a batch's options (:func:`ik_client.sharding.batch_fields`)."""
        opts = dict(options)
        task = [opts.pop(k, None) for k in ("axes", "posture", "posture_weight")]
        seed, fields = sharding.batch_fields(opts)
        body = self._seed(model, seed) | fields
        return body | self._task_fields(model, body, *task)

    def register(
        self,
        model: str,
        urdf: str,
        tip: str,
        lock: Sequence[str] = (),
        *,
        tips: Sequence[str] = (),
        description: str = "",
        replace: bool = False,
        timeout: float | None = None,
        unlock: Sequence[str] = (),
    ) -> ModelInfo:
        """Register a model from URDF text (every instance registers it; the first reply counts).

        Registering the same content again under the same id answers as the first time. Other
        content under a used id raises :class:`~ik_client.errors.ModelExistsError` unless
        ``replace`` is true: then the model is replaced and its open sessions are closed.

        Args:
            model: the id (``[a-z0-9_-]{1,64}``).
            urdf: URDF text (meshes are never read).
            tip: default tip frame.
            lock: joints to lock at neutral (on a tip's chain or not).
            tips: further tip frames.
            description: one line for listings.
            replace: replace a model registered under this id with other content.
            timeout: [s] (default: the client's timeout plus 30 s for the service's build).
            unlock: joints off the tips' root-to-tip chains to keep movable (by default only the
                chains' joints move; every other joint is locked at neutral).

        Raises:
            ModelExistsError: the id is taken by other content (or a preset) and ``replace`` is
                false.
            ModelReadOnlyError: ``replace`` of a preset.
            InvalidModelError, TooLargeError, InvalidLinkError, InvalidJointError: the URDF.
        """
        body: dict[str, Any] = {"urdf": urdf, "tip": tip, "lock": list(lock)}
        if tips:
            body["tips"] = list(tips)
        if unlock:
            body["unlock"] = list(unlock)
        if description:
            body["description"] = description
        if replace:
            body["replace"] = True
        if timeout is None:
            timeout = self.timeout + 30.0
        info = ModelInfo.from_wire(self.request(keys.svc(model, "register"), body, timeout))
        self._info[model] = info
        return info

    def unregister(self, model: str, timeout: float | None = None) -> Unregistered:
        """Remove a registered model from every instance (the first reply counts).

        Its open sessions are closed (their status says ``model_unregistered``) and its stored
        record is removed.

        Raises:
            ModelNotFoundError: no such registered model.
            ModelReadOnlyError: the model is a preset.
        """
        r = self.request(keys.svc(model, "unregister"), {}, timeout)
        self._info.pop(model, None)
        return Unregistered.from_wire(r)

    def open_session(self, model: str, **params: Any) -> Any:
        """Open a streaming differential-IK session (see :mod:`ik_client.session`)."""
        from ik_client.session import open_session

        with transport.zenoh_errors(f"open a session on {model}"):
            return open_session(self._z(), model, **params)


__all__ = ["IKClient"]
