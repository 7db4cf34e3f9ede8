"""The pool's bookkeeping without processes: fair queue, batch tasks, limits and deadlines."""

from __future__ import annotations

import io
import math
from typing import Any

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ik_service.errors import InvalidOptions, TooLarge
from ik_service.wire import handlers, jobs
from ik_service.wire.batch import BatchTask
from ik_service.wire.codes import Code
from ik_service.wire.config import Limits, ServiceConfig
from ik_service.wire.fairq import FairQueue, Job, SingleTask, Task

NOW = 1000.0


def single(
    client: str,
    name: str,
    answers: dict[str, jobs.Answer],
    deadline: float = math.inf,
    budget_ms: float = 5.0,
    long: bool = False,
) -> SingleTask:
    """A one-solve task whose job carries its name as the model id."""

    def done(answer: jobs.Answer) -> None:
        assert name not in answers, f"{name} answered twice"
        answers[name] = answer

    def job(cut_ms: float | None) -> jobs.SolveJob:
        return jobs.SolveJob(name, False, b"", cut_ms)

    return SingleTask(client, deadline, budget_ms, long, job, done)


def label(job: Job) -> str:
    """A single task's name, with ``@budget`` when its budget was cut."""
    solve = jobs.decode(job.message)
    assert isinstance(solve, jobs.SolveJob)
    return solve.model if solve.timeout_ms is None else f"{solve.model}@{solve.timeout_ms:g}"


def take_all(q: FairQueue, held: dict[str, int] | None = None) -> list[str]:
    out = []
    expired: list[Task] = []
    while (taken := q.take(NOW, lambda c: (held or {}).get(c, 0), expired)) is not None:
        out.append(label(taken[1]).split("@")[0])
    return out


def test_clients_are_served_round_robin_and_each_clients_requests_too() -> None:
    q = FairQueue(long_cap=1)
    answers: dict[str, jobs.Answer] = {}
    for i in range(4):
        q.add(single("a", f"a{i}", answers))  # a busy client, first in line
    q.add(single("b", "b0", answers))
    q.add(single("c", "c0", answers))
    q.add(single("b", "b1", answers))
    assert len(q) == 7 and q.waiting_targets() == 7
    assert take_all(q) == ["a0", "b0", "c0", "a1", "b1", "a2", "a3"]
    assert len(q) == 0 and not answers


def test_one_clients_long_jobs_never_take_every_worker() -> None:
    q = FairQueue(long_cap=1)
    answers: dict[str, jobs.Answer] = {}
    for i in range(3):
        q.add(single("a", f"long{i}", answers, long=True))
    q.add(single("a", "short", answers))
    expired: list[Task] = []
    held = {"a": 1}  # a already holds one worker with a long job
    taken = q.take(NOW, lambda c: held.get(c, 0), expired)
    assert taken is not None and label(taken[1]) == "short"  # its short work still goes
    assert q.take(NOW, lambda c: held.get(c, 0), expired) is None  # its long work waits
    q.add(single("b", "b-long", answers, long=True))
    taken = q.take(NOW, lambda c: held.get(c, 0), expired)
    assert taken is not None and label(taken[1]) == "b-long"  # another client's does not
    assert take_all(q, {"a": 0}) == ["long0", "long1", "long2"]


def test_a_solve_gets_the_time_left_and_is_not_started_with_none_left() -> None:
    q = FairQueue()
    answers: dict[str, jobs.Answer] = {}
    q.add(single("a", "gone", answers, deadline=NOW, budget_ms=5))  # no time left
    q.add(single("a", "short", answers, deadline=NOW + 0.004, budget_ms=5))  # 4 of its 5 ms left
    q.add(single("a", "fits", answers, deadline=NOW + 0.006, budget_ms=5))
    expired: list[Task] = []
    taken = q.take(NOW, lambda c: 0, expired)
    assert taken is not None and label(taken[1]) == "short@4"  # its budget cut to what is left
    assert taken[1].budget_ms == pytest.approx(4.0)
    taken = q.take(NOW, lambda c: 0, expired)
    assert taken is not None and label(taken[1]) == "fits" and taken[1].budget_ms == 5.0
    assert len(expired) == 1 and len(q) == 0
    expired[0].drop(int(Code.TIMED_OUT), "not started: deadline")
    assert answers["gone"] == jobs.Failed(int(Code.TIMED_OUT), "not started: deadline")
    q.add(single("b", "old", answers, deadline=NOW + 1.0))
    assert q.expire(NOW + 0.5) == [] and len(q.expire(NOW + 1.0)) == 1


def test_a_gone_clients_tasks_are_removed_and_others_kept() -> None:
    q = FairQueue()
    answers: dict[str, jobs.Answer] = {}
    for i in range(3):
        q.add(single("gone", f"g{i}", answers))
    q.add(single("here", "h0", answers))
    removed = q.remove_client("gone")
    assert sorted(t.client for t in removed) == ["gone"] * 3 and len(q) == 1
    assert q.remove_client("nobody") == []
    assert take_all(q) == ["h0"]


@settings(max_examples=150, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(["add", "take", "expire", "gone"]),
            st.integers(0, 3),  # client
            st.booleans(),  # long
            st.floats(0.0, 0.05),  # deadline offset [s]
        ),
        max_size=60,
    )
)
def test_every_task_is_handed_out_or_answered_exactly_once(ops: list[Any]) -> None:
    q = FairQueue(long_cap=1)
    answers: dict[str, jobs.Answer] = {}
    handed: list[str] = []
    held: dict[str, int] = {}
    now = NOW
    names = []
    for k, (op, c, long, offset) in enumerate(ops):
        client = f"c{c}"
        now += 0.001
        if op == "add":
            name = f"t{k}"
            names.append(name)
            q.add(single(client, name, answers, deadline=now + offset, budget_ms=5, long=long))
        elif op == "take":
            expired: list[Task] = []
            taken = q.take(now, lambda c: held.get(c, 0), expired)
            for t in expired:
                assert t.expired(now)
                t.drop(int(Code.TIMED_OUT), "x")
            if taken is not None:
                task, job = taken
                assert not task.expired(now), "an expired task was started"
                assert not (job.long and held.get(task.client, 0) >= 1), "long cap broken"
                if job.long:
                    held[task.client] = held.get(task.client, 0) + 1
                handed.append(label(job).split("@")[0])
        elif op == "expire":
            for t in q.expire(now):
                t.drop(int(Code.TIMED_OUT), "x")
        else:
            for t in q.remove_client(client):
                t.drop(int(Code.TIMED_OUT), "gone")
        assert len(q) == sum(1 for _ in q) == q.waiting_targets()
    for t in q.clear():
        t.drop(int(Code.FAILURE), "shutdown")
    assert len(handed) == len(set(handed))
    assert sorted(handed + list(answers)) == sorted(names)  # each once: started or answered


# -- batch tasks ------------------------------------------------------------------------------


class FakeBatch:
    """A BatchTask with recording callbacks; answers chunks as a worker would."""

    def __init__(self, n: int, chunk: int, deadline: float = math.inf) -> None:
        self.replies: list[bytes] = []
        self.requeued = 0
        self.task = BatchTask(
            client="c", deadline=deadline, budget_ms=5.0, long=False, model="m", trace=False,
            request={"v": 1, "request_id": "r", "timeout_ms": 5.0},
            targets=[{"i": i} for i in range(n)], chunk_targets=chunk, chunk_ms=20.0,
            reply=self.replies.append, emit=lambda traces: None, requeue=self._requeue,
        )  # fmt: skip

    def _requeue(self, task: Task) -> None:
        self.requeued += 1

    @staticmethod
    def answer(job: Job, count: int | None = None) -> tuple[list[int], jobs.ChunkAnswer]:
        """The indices a chunk holds and a worker's answer for its first ``count`` targets."""
        chunk = jobs.decode(job.message)
        assert isinstance(chunk, jobs.ChunkJob)
        targets = msgpack.unpackb(chunk.request, raw=False)["targets"]
        idx = [t["i"] for t in targets]
        assert idx[0] == chunk.offset and chunk.model == "m" and chunk.slice_ms <= 20.0
        done = idx[: len(idx) if count is None else count]
        packed = b"".join(
            msgpack.packb({"error_code": 1, "error_name": "SUCCESS", "message": "", "i": i})
            for i in done
        )
        return idx, jobs.ChunkAnswer(len(done), len(done), packed)

    def reply(self) -> dict[str, Any]:
        assert len(self.replies) == 1, f"{len(self.replies)} replies"
        out: dict[str, Any] = msgpack.unpackb(self.replies[0], raw=False)
        return out


def test_a_batch_hands_out_chunks_takes_back_what_a_slice_left_and_replies_in_order() -> None:
    b = FakeBatch(10, chunk=4)
    assert b.task.waiting() == 10
    handed = [b.task.next_job(NOW) for _ in range(3)]
    assert all(j is not None for j in handed) and b.task.next_job(NOW) is None
    assert b.task.waiting() == 0
    # the first chunk's slice ended after one target: three go back to the front
    idx, ans = b.answer(handed[0], count=1)  # type: ignore[arg-type]
    assert idx == [0, 1, 2, 3]
    handed[0].done(ans)  # type: ignore[union-attr]
    assert b.requeued == 1 and b.task.waiting() == 3 and not b.replies
    for j in handed[1:]:
        j.done(b.answer(j)[1])  # type: ignore[union-attr, arg-type]
    rest = b.task.next_job(NOW)
    assert rest is not None and b.answer(rest)[0] == [1, 2, 3]
    rest.done(b.answer(rest)[1])
    r = b.reply()
    assert r["request_id"] == "r" and r["error_name"] == "SUCCESS" and r["solved"] == 10
    assert [x["i"] for x in r["results"]] == list(range(10))


def test_a_dropped_batch_stops_starting_chunks_and_replies_once_nothing_runs() -> None:
    b = FakeBatch(9, chunk=3)
    running = b.task.next_job(NOW)
    assert running is not None
    b.task.drop(int(Code.TIMED_OUT), "not started: deadline")
    assert b.task.next_job(NOW) is None and not b.replies  # waits for the running chunk
    running.done(b.answer(running, count=2)[1])  # its slice left one: not restarted either
    r = b.reply()
    assert r["error_name"] == "SUCCESS" and r["solved"] == 2 and "7 of 9" in r["message"]
    assert [x.get("i") for x in r["results"][:2]] == [0, 1]
    assert all(x["error_name"] == "TIMED_OUT" and "solution" not in x for x in r["results"][2:])
    assert b.requeued == 0


def test_a_batch_chunk_whose_worker_failed_is_answered_failure_in_place() -> None:
    b = FakeBatch(6, chunk=3)
    first, second = b.task.next_job(NOW), b.task.next_job(NOW)
    assert first is not None and second is not None
    second.done(jobs.Failed(int(Code.FAILURE), "worker process died (exit code -9); retry"))
    first.done(b.answer(first)[1])
    r = b.reply()
    assert [x["error_name"] for x in r["results"]] == ["SUCCESS"] * 3 + ["FAILURE"] * 3
    assert "died" in r["results"][4]["message"] and r["solved"] == 3


def test_no_batch_target_searches_past_the_deadline() -> None:
    b = FakeBatch(8, chunk=4, deadline=NOW + 0.012)  # 12 ms left, targets of 5 ms
    job = b.task.next_job(NOW)
    assert job is not None
    chunk = jobs.decode(job.message)
    assert isinstance(chunk, jobs.ChunkJob)
    sub, slice_ms = chunk.request, chunk.slice_ms
    assert slice_ms == pytest.approx(7.0)  # 12 - 5: a target started by then ends by 12 ms
    assert msgpack.unpackb(sub, raw=False)["timeout_ms"] == 5.0
    assert job.budget_ms == pytest.approx(12.0)  # the watchdog's view: slice + one target
    late = b.task.next_job(NOW + 0.009)  # 3 ms left: one target, with those 3 ms
    assert late is not None
    chunk = jobs.decode(late.message)
    assert isinstance(chunk, jobs.ChunkJob)
    sub, slice_ms = chunk.request, chunk.slice_ms
    assert slice_ms == 0 and msgpack.unpackb(sub, raw=False)["timeout_ms"] == pytest.approx(3.0)
    assert late.budget_ms == pytest.approx(3.0)
    assert not b.task.expired(NOW + 0.0119) and b.task.expired(NOW + 0.012)


# -- limits, deadlines, the worker's slice ----------------------------------------------------


def test_work_limit_names_the_limit_and_how_to_split() -> None:
    limits = Limits()
    assert handlers.check_work(10_000, 5.0, limits) == 50_000  # the largest batch at 5 ms fits
    with pytest.raises(TooLarge) as exc:
        handlers.check_work(32, 2000.0, limits)
    assert "max_work_ms" in exc.value.message and "at most 30 targets" in exc.value.message
    with pytest.raises(TooLarge, match="lower timeout_ms to at most 10"):
        handlers.check_work(2, 20.0, Limits(max_work_ms=10))


def test_deadline_is_given_or_derived_and_bounded() -> None:
    limits = Limits(deadline_margin_ms=100, max_deadline_ms=20_000)
    assert handlers.deadline_ms({}, 4, 5.0, limits) == 120.0
    assert handlers.deadline_ms({"deadline_ms": 300}, 4, 5.0, limits) == 300.0
    assert handlers.deadline_ms({"deadline_ms": 1e9}, 4, 5.0, limits) == 20_000.0
    with pytest.raises(InvalidOptions, match="at least timeout_ms"):
        handlers.deadline_ms({"deadline_ms": 4}, 1, 5.0, limits)


def test_restarts_limit_and_config_checks() -> None:
    limits = Limits(max_restarts=77)
    assert handlers.options({"max_restarts": 77}, limits).max_restarts == 77
    with pytest.raises(InvalidOptions, match=r"\[0, 77\]"):
        handlers.options({"max_restarts": 78}, limits)
    with pytest.raises(InvalidOptions, match="max_queued_targets"):
        ServiceConfig(limits=Limits(max_batch=100, max_queued_targets=99)).validate()
    with pytest.raises(InvalidOptions, match="watchdog_margin_ms"):
        ServiceConfig(limits=Limits(watchdog_margin_ms=0)).validate()


def test_worker_stops_a_chunk_when_its_slice_has_passed() -> None:
    from ik_service.wire.worker import SolverState

    state = SolverState(["ur5"], Limits())
    far = {"position": [5.0, 0.0, 0.0], "orientation": [0, 0, 0, 1]}
    sub = msgpack.packb({"v": 1, "targets": [far] * 5, "timeout_ms": 2.0})

    def chunk(slice_ms: float) -> tuple[int, bytes]:
        answer = state.handle(jobs.ChunkJob("ur5", False, sub, 0, slice_ms))
        assert isinstance(answer, jobs.ChunkAnswer)
        return answer.answered, answer.results

    n, packed = chunk(0)
    assert n == 1 and len(list(msgpack.Unpacker(io.BytesIO(packed)))) == 1  # the first always runs
    assert chunk(1e6)[0] == 5


def test_new_limits_come_from_toml_and_flags(tmp_path: Any) -> None:
    from ik_service.wire.config import load_toml
    from ik_service.wire.main import build, parser

    f = tmp_path / "svc.toml"
    f.write_text("[limits]\nmax_work_ms = 1000\nchunk_ms = 5\nwatchdog_margin_ms = 300\n")
    cfg = load_toml(f)
    assert (cfg.limits.max_work_ms, cfg.limits.chunk_ms, cfg.limits.watchdog_margin_ms) == (
        1000,
        5,
        300,
    )
    args = parser().parse_args(
        ["--service-config", str(f), "--max-work-ms", "2000", "--max-restarts", "50",
         "--deadline-margin-ms", "250", "--max-deadline-ms", "30000", "--max-queued-targets",
         "20000", "--chunk-ms", "7", "--max-iterations", "300"]
    )  # fmt: skip
    lim = build(args)[0].limits
    assert (lim.max_work_ms, lim.max_restarts, lim.deadline_margin_ms) == (2000, 50, 250)
    assert (lim.max_deadline_ms, lim.max_queued_targets, lim.chunk_ms) == (30000, 20000, 7)
    assert (lim.max_iterations, lim.watchdog_margin_ms) == (300, 300)  # TOML, under the flags
