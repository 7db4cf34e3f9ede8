"""The tracer's view of a session: one :class:`~ik_service.diffik.records.TickRecord` per tick.

A session with an ``on_tick`` hook hands each tick's values to a :class:`TickRecorder`, which
adds what the tracer needs beyond the published reference (the Jacobian's bytes when the
condition number is due, the tip pose) and calls the hook. Values it already holds, copied
(``tobytes``) where the core reuses its buffers; nothing is converted on the tick thread.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from ik_service.diffik.records import Target, TickRecord, TraceHeader
from ik_service.diffik.tick import DiffIK

COND_EVERY = 10
"""The condition number in traces is refreshed every 10 ticks (an eigenvalue solve)."""


class TickRecorder:
    """Builds and hands over the tick records of one session.

    Args:
        header: what every record of the session shares.
        on_tick: the tracer's hook.
        core: the session's differential-IK core (read for the tip pose).
    """

    def __init__(
        self, header: TraceHeader, on_tick: Callable[[TickRecord], None], core: DiffIK
    ) -> None:
        self.header = header
        self.on_tick = on_tick
        self._core = core
        self._cond_due = True  # the next record with a Jacobian carries it
        self._idle_pose: Any = None  # tip pose while no target was ever received

    def moved(self) -> None:
        """The reference was re-synchronised to measured joints (the idle pose changed)."""
        self._idle_pose = None

    def record(
        self, tick: int, now: int, stamp: int, state: str, errors: tuple[Any, Any],
        q: list[float], dq: list[float], lateness_ns: int, age_s: float | None,
        target: Target | None, info: Any, min_distance: float | None = None,
    ) -> None:  # fmt: skip
        """Hand the tracer this tick's record.

        ``errors``: position and rotation norms [m, rad]; ``min_distance``: the closest
        collision pair's distance [m], with collision avoidance (else None).
        """
        cond, achieved = self._values(tick, target, info)
        self.on_tick(
            TickRecord(self.header, tick, now, stamp, state, errors[0], errors[1], q, dq,
                       lateness_ns, age_s, cond, target, achieved, min_distance)
        )  # fmt: skip

    def _values(self, tick: int, target: Target | None, info: Any) -> tuple[Any, Any]:
        """``(cond, achieved)`` of a tick record (see :class:`TickRecord`).

        The core's ``R``, ``p``, ``J`` are buffers reused by the next tick: their bytes are
        copied; ``J`` only when the condition number is due.
        """
        if info is not None:
            achieved: Any = (info.R.tobytes(), info.p.tobytes())
            if self._cond_due or tick % COND_EVERY == 1:
                self._cond_due = False
                return info.J.tobytes(), achieved
            return None, achieved  # the condition number is unchanged since the last record
        self._cond_due = True
        if target is not None:  # the final record of a halted session that closes
            return math.nan, self._core.pose()
        if self._idle_pose is None:  # no target yet: q changes only on resync
            self._idle_pose = self._core.pose()
        return math.nan, self._idle_pose


__all__ = ["COND_EVERY", "TickRecorder"]
