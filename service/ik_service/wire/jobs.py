"""The messages between the service and its worker processes: named jobs and answers.

One persistent pipe per worker carries bytes: a one-byte op and a msgpack list of the fields, in
the order of the NamedTuple (no pickling of objects). :func:`encode` and :func:`decode` are the
only code that knows the layout; both ends speak the NamedTuples.

Jobs (service -> worker):

- :class:`SolveJob` (``S``): one solve;
- :class:`ChunkJob` (``B``): a chunk of a batch;
- :class:`RegisterJob` (``M``) / :class:`UnregisterJob` (``U``): add or drop a model.

Answers (worker -> service, and made by the pool itself for work that never ran):

- :class:`SolveAnswer` (``R``): the encoded reply of a solve;
- :class:`ChunkAnswer` (``C``): the results of a chunk's first ``answered`` targets;
- :class:`Ack` (``A``): a registration done;
- :class:`Failed` (``E``): the job did not run or failed (a wire code and a message).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import msgpack
from ik_contract.codes import Code

from ik_service.wire.records import Registration


class SolveJob(NamedTuple):
    """One solve.

    Attributes:
        model: model id.
        trace: record the per-iteration trace.
        request: the checked solve request, as its msgpack bytes.
        timeout_ms: budget [ms] replacing the request's (what is left after the service's first
            pass, or of the deadline), or None.
        first_start: the starts the first pass tried (the search resumes after them).
    """

    model: str
    trace: bool
    request: bytes
    timeout_ms: float | None = None
    first_start: int = 0


class ChunkJob(NamedTuple):
    """A chunk of a batch: targets solved until a time slice has passed (the first always).

    Attributes:
        model: model id.
        trace: record per-iteration traces.
        request: a batch request holding the chunk's targets, as msgpack bytes.
        offset: index of the chunk's first target in the whole batch.
        slice_ms: no target starts once this long has passed [ms] (0: only the first).
    """

    model: str
    trace: bool
    request: bytes
    offset: int
    slice_ms: float


class RegisterJob(NamedTuple):
    """Add a model: its id and the fields of its :class:`~ik_service.wire.records.Registration`."""

    model: str
    urdf: str
    tip: str
    lock: list[str]
    tips: list[str]
    description: str
    unlock: list[str]

    @classmethod
    def of(cls, model: str, reg: Registration) -> RegisterJob:
        """The job that adds ``reg`` under ``model``."""
        return cls(
            model,
            reg.urdf,
            reg.tip,
            list(reg.lock),
            list(reg.tips),
            reg.description,
            list(reg.unlock),
        )

    def registration(self) -> Registration:
        """The registration these fields carry."""
        return Registration.of(
            {"urdf": self.urdf, "tip": self.tip, "lock": self.lock, "tips": self.tips,
             "description": self.description, "unlock": list(self.unlock)}
        )  # fmt: skip


class UnregisterJob(NamedTuple):
    """Drop a model."""

    model: str


class SolveAnswer(NamedTuple):
    """A solve's encoded reply (sent to the client as it is) and its traces when recorded."""

    reply: bytes
    traces: list[Any] | None = None


class ChunkAnswer(NamedTuple):
    """A chunk's results: the first ``answered`` targets, ``solved`` of them successfully.

    Attributes:
        answered: targets answered (from the chunk's first; the slice may end it early).
        solved: how many were solved.
        results: their result maps, msgpack-encoded one after the other.
        traces: their traces when recorded.
    """

    answered: int
    solved: int
    results: bytes
    traces: list[Any] | None = None


class Ack(NamedTuple):
    """A registration or unregistration done."""


class Failed(NamedTuple):
    """A job that did not run or failed: the wire code to answer and why."""

    code: int
    message: str


Job = SolveJob | ChunkJob | RegisterJob | UnregisterJob
Answer = SolveAnswer | ChunkAnswer | Ack | Failed

_OPS: dict[type, bytes] = {
    SolveJob: b"S",
    ChunkJob: b"B",
    RegisterJob: b"M",
    UnregisterJob: b"U",
    SolveAnswer: b"R",
    ChunkAnswer: b"C",
    Ack: b"A",
    Failed: b"E",
}
_TYPES: dict[bytes, type] = {op: cls for cls, op in _OPS.items()}


def encode(message: Job | Answer) -> bytes:
    """The pipe bytes of a job or an answer: its op byte and its fields as a msgpack list."""
    return _OPS[type(message)] + msgpack.packb(list(message), use_bin_type=True)


def decode(data: bytes) -> Job | Answer:
    """The job or answer of some pipe bytes (:func:`encode`'s inverse).

    Raises:
        ValueError: unknown op, or fields that do not fit it.
    """
    cls = _TYPES.get(data[:1])
    if cls is None:
        raise ValueError(f"unknown worker message op {data[:1]!r}")
    fields = msgpack.unpackb(data[1:], raw=False)
    try:
        return cls(*fields)
    except TypeError as exc:
        raise ValueError(f"{cls.__name__}: {exc}") from None


def decode_job(data: bytes) -> Job:
    """The job of some pipe bytes (the worker's side of :func:`decode`).

    Raises:
        ValueError: not a job's bytes.
    """
    job = decode(data)
    if not isinstance(job, SolveJob | ChunkJob | RegisterJob | UnregisterJob):
        raise ValueError(f"a worker takes jobs, got an answer: {type(job).__name__}")
    return job


def answer_of(data: bytes) -> Answer:
    """The answer of some pipe bytes (the pool's side); bytes that are none are a failure."""
    try:
        answer = decode(data)
    except ValueError as exc:
        return Failed(int(Code.FAILURE), f"worker answered something unreadable: {exc}")
    if isinstance(answer, SolveJob | ChunkJob | RegisterJob | UnregisterJob):
        return Failed(int(Code.FAILURE), f"worker answered a job: {type(answer).__name__}")
    return answer


__all__ = [
    "Ack",
    "Answer",
    "ChunkAnswer",
    "ChunkJob",
    "Failed",
    "Job",
    "RegisterJob",
    "SolveAnswer",
    "SolveJob",
    "UnregisterJob",
    "answer_of",
    "decode",
    "decode_job",
    "encode",
]
