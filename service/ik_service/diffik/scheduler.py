"""The tick scheduler: one thread runs the ticks of many sessions at absolute deadlines.

Each session has its own period; its k-th deadline is ``start + k * period`` on the monotonic
clock. The thread sleeps (``threading.Event.wait``, never a busy loop: zenoh callbacks in the same
process need the interpreter) until the earliest deadline, runs that session's tick and passes it
the lateness ``now - deadline``. A tick that ends after its session's next deadline has overrun:
the missed deadlines are counted in ``session.overruns`` and skipped (the reference then advances
by one period per tick actually run, never in a burst).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from typing import Protocol

log = logging.getLogger(__name__)


class Tickable(Protocol):
    """What the scheduler needs from a session."""

    period_ns: int
    overruns: int

    @property
    def closed(self) -> bool:
        """True once the session needs no more ticks."""
        ...

    def tick(self, now_ns: int | None = None, lateness_ns: int = 0) -> None:
        """Run one tick."""
        ...

    def abort(self, reason: str) -> None:
        """Close at once after a failure."""
        ...


TickHook = Callable[[Tickable, int, int], None]
"""``on_tick(session, lateness_ns, compute_ns)``, for benchmarks."""


class _Entry:
    __slots__ = ("deadline", "session")

    def __init__(self, session: Tickable, deadline: int) -> None:
        self.session = session
        self.deadline = deadline


class Scheduler:
    """Runs session ticks at absolute deadlines in one thread."""

    def __init__(
        self,
        *,
        name: str = "diffik-ticks",
        clock: Callable[[], int] = time.monotonic_ns,
        on_tick: TickHook | None = None,
        realtime_priority: int | None = None,
    ) -> None:
        """Create a stopped scheduler.

        Args:
            name: thread name.
            clock: monotonic clock [ns].
            on_tick: optional hook called after each tick with the lateness and compute time [ns].
            realtime_priority: run the thread under ``SCHED_FIFO`` at this priority (1-99) when
                the OS allows it (Linux, root or ``CAP_SYS_NICE``); None keeps the normal policy.
                The thread never spins (it sleeps until each deadline), so this only makes its
                wake-ups punctual on a loaded machine.

        """
        self._name = name
        self._rt = realtime_priority
        self.realtime = False
        self._clock = clock
        self.on_tick = on_tick
        self._entries: list[_Entry] = []
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = False
        self._thread: threading.Thread | None = None

    def __len__(self) -> int:
        return len(self._entries)

    def add(self, session: Tickable) -> None:
        """Schedule a session; its first tick comes within one to two periods.

        Its phase (deadline modulo period) is chosen as far as possible from the phases of the
        sessions already scheduled with the same period, so that their ticks do not queue up
        behind each other (which would add up to ``(k - 1)`` tick durations of lateness).
        """
        period = session.period_ns
        now = self._clock()
        with self._lock:
            phases = [e.deadline % period for e in self._entries if e.session.period_ns == period]
            phase = _free_phase(phases, period)
            first = now + period
            first += (phase - first) % period
            self._entries = [*self._entries, _Entry(session, first)]
        self._wake.set()

    def remove(self, session: Tickable) -> None:
        """Stop ticking a session (no-op if it is not scheduled)."""
        with self._lock:
            self._entries = [e for e in self._entries if e.session is not session]
        self._wake.set()

    def start(self) -> None:
        """Start the thread (idempotent)."""
        if self._thread is not None:
            return
        self._stop = False
        self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the thread and wait for it (at most ``timeout`` [s])."""
        self._stop = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def _run(self) -> None:
        if self._rt is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self._rt))
                self.realtime = True
            except (AttributeError, OSError) as exc:
                log.warning("SCHED_FIFO not available for %s (%s); normal policy", self._name, exc)
        clock, wake = self._clock, self._wake
        while not self._stop:
            entries = self._entries
            if not entries:
                wake.wait(0.1)
                wake.clear()
                continue
            entry = min(entries, key=_deadline)
            deadline = entry.deadline
            wait_ns = deadline - clock()
            if wait_ns > 0:
                if wake.wait(wait_ns / 1e9):
                    wake.clear()  # sessions changed: choose again
                continue
            self.run_entry(entry, deadline)

    def run_entry(self, entry: _Entry, deadline: int) -> None:
        """Run one due tick and move the entry's deadline on (skipping missed deadlines)."""
        clock = self._clock
        session = entry.session
        start = clock()
        try:
            session.tick(start, start - deadline)
        except Exception as exc:  # a failing tick closes its session, never the scheduler
            log.exception("tick of session %s failed; closing it", getattr(session, "sid", "?"))
            try:
                session.abort(f"internal error: {exc}")
            except Exception:
                log.exception("abort failed")
        end = clock()
        if self.on_tick is not None:
            self.on_tick(session, start - deadline, end - start)
        if session.closed:
            self.remove(session)
            return
        period = session.period_ns
        nxt = deadline + period
        if end >= nxt:
            missed = (end - deadline) // period
            session.overruns += missed
            nxt = deadline + (missed + 1) * period
        entry.deadline = nxt


def _free_phase(phases: list[int], period: int, slots: int = 16) -> int:
    """A phase in ``[0, period)`` farthest (circularly) from every phase in ``phases``."""
    if not phases:
        return 0
    best, best_gap = 0, -1
    for i in range(slots):
        cand = i * period // slots
        gap = min(min((cand - p) % period, (p - cand) % period) for p in phases)
        if gap > best_gap:
            best, best_gap = cand, gap
    return best


def _deadline(entry: _Entry) -> int:
    return entry.deadline
