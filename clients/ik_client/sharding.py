"""Client-side sharding: one batch spread over every live service instance, results in order.

zenoh routes a query with the default target to the one nearest complete queryable, so several
instances behind a router share nothing by themselves. Here the client addresses each instance
on its own key (:func:`ik_contract.keys.instance_svc`, ``.../svc/solve/@<zid>``) and **pulls**:

- the targets are cut into chunks of ``chunk`` targets, read from the source lazily;
- each live instance runs ``in_flight`` slots (default: twice its worker count plus two, which
  keeps its workers fed through the hops of a loaded machine), and a slot
  takes the next chunk only when its previous one is answered, so a faster instance takes more;
- a ``BUSY`` answer gives the chunk back and the instance backs off (doubling, bounded);
- when an instance's liveliness token ``<prefix>/alive/service/<zid>`` disappears, or a chunk
  of it gets no answer within ``chunk_timeout`` (or none at all: it does not serve the model),
  its outstanding chunks go back to the queue and the instance takes no more;
- the first answer of a chunk counts, a late second one is dropped: nothing is lost or doubled;
- results come out in source order, and at most ``window`` chunks are held (sent, or answered
  and waiting for an earlier one), which bounds the memory for a source of any length; when
  the next chunk to yield has been out three times the average round trip and a slot of
  another instance has nothing else to do, it asks for that chunk too (a straggler on a slow or
  loaded instance does not hold the others back).

:class:`Shards` is what ``IKClient.solve_batch`` and ``IKClient.solve_stream`` iterate.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import zenoh
from ik_contract import keys
from ik_contract.codes import Code

from ik_client import transport
from ik_client.errors import NoServiceError, ProtocolError, error_for
from ik_client.types import SolveResult, as_pose, solve_options

CHUNK = 200
"""Default targets per chunk (one query)."""
BACKOFF_S = (0.01, 0.5)
"""First and longest wait of an instance after a BUSY answer [s] (doubling in between)."""

BATCH_OPTIONS = frozenset(
    (
        "seed",
        "tip",
        "timeout_ms",
        "tolerance",
        "weights",
        "mode",
        "rng_seed",
        "max_iterations",
        "max_restarts",
    )
)
"""The per-target options of a batch (as ``IKClient.solve``)."""


def batch_fields(options: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    """``(seed, option fields)`` of a batch's keyword options (None values left out).

    Raises:
        TypeError: an option that is not one of :data:`BATCH_OPTIONS`.
    """
    unknown = sorted(set(options) - BATCH_OPTIONS)
    if unknown:
        raise TypeError(f"unknown solve options {unknown}; valid: {sorted(BATCH_OPTIONS)}")
    opts = dict(options)
    seed = opts.pop("seed", None)
    return seed, solve_options(opts.pop("tolerance", None), opts.pop("weights", None), **opts)


@dataclass
class _Instance:
    zid: str
    slots: int
    live: bool = True
    backoff_s: float = 0.0
    threads: list[threading.Thread] = field(default_factory=list)


@dataclass
class _Chunk:
    index: int
    targets: list[dict[str, Any]]
    owners: set[str] = field(default_factory=set)  # instances it is outstanding on
    sent: float = 0.0  # when it was last sent [monotonic s]


class Shards:
    """Iterate the results of ``targets`` solved across the live instances (see module docstring).

    Args:
        z: the client's zenoh session.
        model: model id.
        targets: poses (anything :func:`ik_client.types.as_pose` takes), read lazily.
        body: the request fields shared by every chunk (options, seed; no targets).
        make_payload: ``body -> bytes`` (adds ``v`` and a fresh ``request_id``).
        chunk: targets per query.
        in_flight: slots per instance (None: :func:`slots_for` its worker count).
        window: most chunks held at once (None: four times the total slots, at least 8).
        chunk_timeout: [s] for one chunk's answer; past it the instance counts as gone.
        wait_s: how long to wait for an instance when none is left [s].

    Attributes:
        shares: targets answered per instance zid.
        solved: targets that succeeded.
        count: targets answered.
    """

    def __init__(
        self,
        z: zenoh.Session,
        model: str,
        targets: Iterable[Any],
        body: dict[str, Any],
        make_payload: Callable[[dict[str, Any]], bytes],
        *,
        chunk: int = CHUNK,
        in_flight: int | None = None,
        window: int | None = None,
        chunk_timeout: float = 30.0,
        wait_s: float = 10.0,
    ) -> None:
        if chunk < 1:
            raise ValueError(f"chunk must be at least 1 target, got {chunk}")
        self.z = z
        self.model = model
        self.body = body
        self.make_payload = make_payload
        self.chunk = chunk
        self.in_flight = in_flight
        self.window = window
        self.chunk_timeout = chunk_timeout
        self.wait_s = wait_s
        self.shares: Counter[str] = Counter()
        self.solved = 0
        self.count = 0
        self._source = iter(targets)
        self._numbers = itertools.count()
        self._exhausted = False
        self._cond = threading.Condition()
        self._queue: deque[_Chunk] = deque()  # chunks given back, sent again first
        self._open: dict[int, _Chunk] = {}  # read, not yet answered
        self._done: dict[int, list[dict[str, Any]]] = {}
        self._next = 0  # next chunk to yield
        self._instances: dict[str, _Instance] = {}
        self._error: BaseException | None = None
        self._closed = False
        self._sub: Any = None
        self._seen: set[str] = set()  # instances asked for (or given) their worker count
        self._rtt = 0.0  # moving average of a chunk's round trip [s] (0: none answered yet)

    # -- instances -------------------------------------------------------------------------------

    def _workers(self) -> dict[str, int]:
        """``zid -> workers`` of the instances serving the model (one info query, target ALL)."""
        out: dict[str, int] = {}
        replies = self.z.get(
            keys.svc(self.model, "info"),
            payload=self.make_payload({}),
            encoding=transport.ENCODING,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=min(self.chunk_timeout, 5.0),
        )
        for reply in replies:
            try:
                r = transport.decode_reply("info", reply)
            except ProtocolError:
                continue
            if r.get("error_code") == Code.SUCCESS and r.get("service"):
                out[str(r["service"])] = int(r.get("workers") or 1)
        return out

    def _on_token(self, sample: zenoh.Sample) -> None:
        zid = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.DELETE:
            self._lose(zid)
        else:
            threading.Thread(target=self._join, args=(zid,), daemon=True).start()

    def _join(self, zid: str) -> None:
        """A token appeared: add the instance if it serves the model."""
        with self._cond:
            if zid in self._seen or self._closed:
                return
            self._seen.add(zid)
        workers = self._workers().get(zid)
        if workers is not None:
            self._add(zid, workers)

    def _add(self, zid: str, workers: int) -> None:
        with self._cond:
            if zid in self._instances or self._closed:
                return
            inst = _Instance(zid, self.in_flight or slots_for(workers))
            self._instances[zid] = inst
            for n in range(inst.slots):
                t = threading.Thread(
                    target=self._slot, args=(inst,), name=f"ik-shard-{zid[:6]}-{n}", daemon=True
                )
                inst.threads.append(t)
                t.start()
            self._cond.notify_all()

    def _lose(self, zid: str) -> None:
        """The instance is gone: its outstanding chunks go back to the queue."""
        with self._cond:
            inst = self._instances.get(zid)
            if inst is None or not inst.live:
                return
            inst.live = False
            for c in self._open.values():
                if zid in c.owners:
                    c.owners.discard(zid)
                    if not c.owners:
                        self._queue.appendleft(c)
            self._cond.notify_all()

    # -- chunks ----------------------------------------------------------------------------------

    def _limit(self) -> int:
        if self.window is not None:
            return max(1, self.window)
        return max(8, 4 * sum(i.slots for i in self._instances.values() if i.live))

    def _take(self, inst: _Instance) -> _Chunk | None:
        """The next chunk for a slot of ``inst`` (None: nothing more for it). Lock held."""
        while True:
            if self._closed or self._error is not None or not inst.live:
                return None
            while self._queue:
                c = self._queue.popleft()
                if c.index in self._open and not c.owners:
                    c.owners.add(inst.zid)
                    c.sent = time.monotonic()
                    return c
            if self._exhausted and not self._open:
                return None
            if not self._exhausted and len(self._open) + len(self._done) < self._limit():
                fresh = self._read()
                if fresh is not None:
                    fresh.owners.add(inst.zid)
                    fresh.sent = time.monotonic()
                    return fresh
                continue
            head = self._open.get(self._next)
            if (
                head is not None
                and inst.zid not in head.owners
                and len(head.owners) < 2
                and self._rtt > 0.0
                and time.monotonic() - head.sent > 3.0 * self._rtt
            ):
                head.owners.add(inst.zid)  # everything waits on it: ask here too, first wins
                head.sent = time.monotonic()
                return head
            self._cond.wait(min(0.5, max(0.01, self._rtt)))

    def _read(self) -> _Chunk | None:
        """The next chunk from the source (None at its end). Lock held."""
        targets = [as_pose(t) for t in itertools.islice(self._source, self.chunk)]
        if not targets:
            self._exhausted = True
            self._cond.notify_all()
            return None
        c = _Chunk(next(self._numbers), targets)
        self._open[c.index] = c
        return c

    def _give_back(self, c: _Chunk, zid: str) -> None:
        with self._cond:
            c.owners.discard(zid)
            if c.index in self._open and not c.owners:
                self._queue.appendleft(c)
            self._cond.notify_all()

    def _slot(self, inst: _Instance) -> None:
        key = keys.instance_svc(self.model, "solve", inst.zid)
        querier = self.z.declare_querier(
            key,
            target=zenoh.QueryTarget.BEST_MATCHING,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=self.chunk_timeout,
        )
        try:
            while True:
                with self._cond:
                    c = self._take(inst)
                if c is None:
                    return
                self._ask(inst, querier, c)
        finally:
            querier.undeclare()

    def _ask(self, inst: _Instance, querier: Any, c: _Chunk) -> None:
        body = dict(self.body, targets=c.targets)
        r: dict[str, Any] | None = None
        try:
            for reply in querier.get(payload=self.make_payload(body), encoding=transport.ENCODING):
                if not transport.is_timeout(reply):
                    r = transport.decode_reply(key_of(querier), reply)
                    break
        except Exception as exc:
            self._fail(exc)
            return
        if r is None:  # no answer in time, or nothing serves this key any more
            self._give_back(c, inst.zid)
            self._lose(inst.zid)
            return
        code = r.get("error_code")
        if code == Code.BUSY:
            self._give_back(c, inst.zid)
            inst.backoff_s = min(BACKOFF_S[1], max(BACKOFF_S[0], 2 * inst.backoff_s))
            time.sleep(inst.backoff_s)
            return
        if code != Code.SUCCESS:
            self._fail(error_for(r))
            return
        inst.backoff_s = 0.0
        results = r.get("results")
        if not isinstance(results, list) or len(results) != len(c.targets):
            self._fail(ProtocolError(f"{key_of(querier)}: a chunk of {len(c.targets)} targets "
                                     f"got {len(results or [])} results"))  # fmt: skip
            return
        with self._cond:
            rtt = time.monotonic() - c.sent
            self._rtt = rtt if self._rtt == 0.0 else 0.9 * self._rtt + 0.1 * rtt
            if self._open.pop(c.index, None) is None:
                return  # answered already by another instance (a straggler asked twice)
            self._done[c.index] = results
            self.shares[inst.zid] += len(results)
            self._cond.notify_all()

    def _fail(self, exc: BaseException) -> None:
        with self._cond:
            if self._error is None:
                self._error = exc
            self._cond.notify_all()

    # -- iteration -------------------------------------------------------------------------------

    def __iter__(self) -> Iterator[SolveResult]:
        """Results in the order of the targets (raises the first request error met)."""
        self._start()
        try:
            while True:
                results = self._next_chunk()
                if results is None:
                    return
                for x in results:
                    res = SolveResult.from_wire(x)
                    self.count += 1
                    self.solved += bool(res.success)
                    yield res
        finally:
            self.close()

    def _start(self) -> None:
        found = self._workers()
        with self._cond:
            self._seen.update(found)
        for zid, workers in found.items():
            self._add(zid, workers)
        self._sub = self.z.liveliness().declare_subscriber(
            keys.service_alive(), self._on_token, history=True
        )

    def _next_chunk(self) -> list[dict[str, Any]] | None:
        lonely_since: float | None = None
        with self._cond:
            while True:
                if self._error is not None:
                    raise self._error
                if self._next in self._done:
                    out = self._done.pop(self._next)
                    self._next += 1
                    self._cond.notify_all()
                    return out
                if self._exhausted and not self._open and not self._queue:
                    return None
                if any(i.live for i in self._instances.values()):
                    lonely_since = None
                else:
                    now = time.monotonic()
                    lonely_since = lonely_since or now
                    if now - lonely_since > self.wait_s:
                        raise NoServiceError(
                            f"no live ik-service instance serves model '{self.model}' (waited "
                            f"{self.wait_s:g} s; {self._next * self.chunk} targets answered)"
                        )
                self._cond.wait(0.2)

    def close(self) -> None:
        """Stop the slots (their current query still ends) and the token subscriber."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:
                pass
            self._sub = None


def slots_for(workers: int) -> int:
    """Default chunks in flight to an instance of ``workers`` workers: ``2 * workers + 2``.

    One chunk per worker being solved, one waiting in the instance's queue, and the others on
    the way (request or reply) so the workers never wait for the client.
    """
    return 2 * max(1, workers) + 2


def key_of(querier: Any) -> str:
    """The key expression of a querier, for messages."""
    return str(querier.key_expr)


__all__ = ["BACKOFF_S", "BATCH_OPTIONS", "CHUNK", "Shards", "batch_fields", "slots_for"]
