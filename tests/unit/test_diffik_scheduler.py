"""The tick scheduler: absolute deadlines, overruns skipped (no burst), failures isolated."""

from __future__ import annotations

import itertools
import threading
import time

from ik_service.diffik import Scheduler


class Fake:
    def __init__(self, rate_hz: float, work_s: float = 0.0, fail_at: int | None = None) -> None:
        self.period_ns = round(1e9 / rate_hz)
        self.overruns = 0
        self.ticks: list[int] = []
        self.work_s = work_s
        self.fail_at = fail_at
        self.aborted: str | None = None
        self._closed = False
        self.sid = "fake"

    @property
    def closed(self) -> bool:
        return self._closed

    def tick(self, now_ns=None, lateness_ns=0) -> None:
        self.ticks.append(now_ns)
        if self.fail_at is not None and len(self.ticks) >= self.fail_at:
            raise RuntimeError("boom")
        if self.work_s:
            end = time.monotonic() + self.work_s
            while time.monotonic() < end:  # simulated slow tick (bounded by work_s)
                pass

    def abort(self, reason: str) -> None:
        self.aborted = reason
        self._closed = True


def wait_for(cond, timeout=5.0):
    deadline = time.monotonic() + timeout
    ev = threading.Event()
    while not cond():
        assert time.monotonic() < deadline, "condition not met in time"
        ev.wait(0.005)


def test_two_rates_keep_their_periods():
    sch = Scheduler()
    a, b = Fake(200), Fake(50)
    sch.add(a)
    sch.add(b)
    sch.start()
    try:
        wait_for(lambda: len(b.ticks) >= 11)
    finally:
        sch.stop()
    # absolute deadlines: the tick count follows elapsed time, gaps average to the period
    span_b = (b.ticks[10] - b.ticks[0]) / 10
    assert abs(span_b - 20e6) < 2e6
    assert len(a.ticks) >= 3.5 * 10


def test_overruns_are_counted_and_skipped():
    sch = Scheduler()
    slow = Fake(500, work_s=0.0065)  # each tick ~3.25 periods
    sch.add(slow)
    sch.start()
    try:
        wait_for(lambda: len(slow.ticks) >= 20)
    finally:
        sch.stop()
    gaps = [(b - a) / 1e6 for a, b in zip(slow.ticks, slow.ticks[1:], strict=False)]
    assert min(gaps) >= 6.0  # never a burst of catch-up ticks
    assert slow.overruns >= 3 * (len(slow.ticks) - 1)


def test_failing_tick_aborts_only_its_session():
    lat: list[int] = []
    sch = Scheduler(on_tick=lambda s, late, comp: lat.append(late))
    bad, good = Fake(200, fail_at=3), Fake(200)
    sch.add(bad)
    sch.add(good)
    sch.start()
    try:
        wait_for(lambda: bad.aborted is not None and len(good.ticks) > 20)
    finally:
        sch.stop()
    assert "boom" in (bad.aborted or "")
    assert len(bad.ticks) == 3 and len(sch) == 1
    assert lat and min(lat) >= 0


def test_sessions_with_one_period_get_spread_phases():
    sch = Scheduler()
    fakes = [Fake(500) for _ in range(8)]
    for f in fakes:
        sch.add(f)
    period = fakes[0].period_ns
    phases = sorted(e.deadline % period for e in sch._entries)
    gaps = [b - a for a, b in itertools.pairwise(phases)] + [period - phases[-1] + phases[0]]
    assert min(gaps) >= period // 16  # 8 sessions spread over 16 slots: none share a phase
