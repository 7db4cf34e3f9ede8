"""The control loop's side of tracing: a bounded buffer and the tick record -> column conversion.

Pure Python and numpy (no rerun). A session hands one **tick record** per tick to
:meth:`RowBuffer.append` (``Session(on_tick=Tracer.row_factory(...))``): a plain tuple of the raw
values the tick already has, in the order of :data:`TICK_FIELDS`. The logger thread drains the
buffer every ``flush_interval_s`` and turns one session's records into numpy columns
(:class:`SessionColumns`, :func:`columns_from_ticks`); every conversion (session time, seconds,
the quaternion, the condition number, NaN for missing errors) happens there, off the control loop.

The buffer takes ownership of a record: the caller must not mutate it (or the lists in it)
after handing it over.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

TICK_FIELDS = (
    "header",
    "tick",
    "now_ns",
    "stamp_ns",
    "state",
    "pos_err",
    "rot_err",
    "q",
    "dq",
    "lateness_ns",
    "target_age_s",
    "cond",
    "target",
    "achieved",
    "min_distance",
)
"""Fields of a tick record, in tuple order (the contract with ``ik_service.diffik.Session``).

- ``header``: one object per session with ``session, model, tip, joint_names, opened_ns`` and the
  functions ``condition(J) -> float`` and ``quaternion(R) -> (x, y, z, w)``
  (``ik_service.diffik.session.TraceHeader``);
- ``tick`` (int), ``now_ns`` (service monotonic clock [ns]; session time is
  ``(now_ns - opened_ns) / 1e9``), ``stamp_ns`` (wall clock [ns]), ``state`` (str);
- ``pos_err``, ``rot_err``: error norms [m], [rad], or None (no target yet: logged as NaN);
- ``q``, ``dq``: lists of joint values / velocities; ``lateness_ns``: int [ns];
  ``target_age_s``: float [s] or None;
- ``cond``: the bytes of the (6, n) float64 Jacobian (C order) when the condition number is
  refreshed, None when unchanged since the session's previous record, or a float (NaN: no
  Jacobian at this tick);
- ``target``: None or an object with ``position`` [x, y, z] and ``orientation`` [x, y, z, w]
  (the target as sent);
- ``achieved``: the tip pose, ``(R bytes (3, 3) float64 C order, p bytes (3,))`` or a
  ``pin.SE3``;
- ``min_distance``: the closest collision pair's distance [m], or None (no collision avoidance;
  a record without the field counts as None).
"""

_F = {name: i for i, name in enumerate(TICK_FIELDS)}
_MIN_D = _F["min_distance"]


class RowBuffer:
    """A bounded, thread-safe queue of pending rows (any number of producers, one consumer).

    ``append`` is one length check and one ``deque.append`` (atomic in CPython), no lock and
    no Python-level frame beyond the call itself; ``drain`` pops what was there when it started.

    Args:
        capacity: rows kept between two drains; further rows are counted in :attr:`dropped`
            and discarded, so a stalled logger never blocks or grows the control loop's memory.

    """

    def __init__(self, capacity: int) -> None:
        self._capacity = capacity
        self._rows: collections.deque[Any] = collections.deque()
        self._drained = 0
        self.dropped = 0
        """Rows discarded because the buffer was full (producers race on it: a lower bound)."""

    def append(self, row: Any) -> None:
        """Store one row (O(1), lock-free)."""
        rows = self._rows
        if len(rows) < self._capacity:
            rows.append(row)
        else:
            self.dropped += 1

    def drain(self) -> list[Any]:
        """Take every pending row, oldest first."""
        rows = self._rows
        out = [rows.popleft() for _ in range(len(rows))]
        self._drained += len(out)
        return out

    @property
    def received(self) -> int:
        """Rows offered so far (drained + pending + dropped)."""
        return self._drained + len(self._rows) + self.dropped

    def __len__(self) -> int:
        return len(self._rows)


@dataclass
class SessionColumns:
    """The rows of one session between two flushes, as columns.

    Attributes:
        session: session id.
        model: model id.
        tip: tip frame.
        joint_names: joint names, the order of the columns of ``q`` and ``dq``.
        tick: (N,) tick index.
        t: (N,) time since session start [s].
        stamp_ns: (N,) wall-clock stamp of the tick [ns since the Unix epoch].
        pos_err: (N,) position error norm [m].
        rot_err: (N,) rotation error norm [rad].
        lateness_s: (N,) how late the tick started after its deadline [s].
        cond: (N,) condition number of the Jacobian.
        q: (N, n) reference joint values [rad] or [m].
        dq: (N, n) joint velocities [rad/s] or [m/s].
        achieved_pos: (N, 3) tip position [m].
        achieved_quat: (N, 4) tip orientation, quaternion x, y, z, w.
        age_rows: (K,) indices of the rows that had a target (``target_age_s`` not None).
        target_age_s: (K,) age of the target at those rows [s].
        target_rows: (M,) indices of the rows that carried a target pose.
        target_pos: (M, 3) target position [m].
        target_quat: (M, 4) target orientation, quaternion x, y, z, w.
        state_rows: indices of the rows where the state changed (the first row counts as a change
            when it differs from the previous flush's last state).
        states: the new state at each of ``state_rows``.

    """

    session: str
    model: str
    tip: str
    joint_names: list[str]
    tick: np.ndarray
    t: np.ndarray
    stamp_ns: np.ndarray
    pos_err: np.ndarray
    rot_err: np.ndarray
    lateness_s: np.ndarray
    cond: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    achieved_pos: np.ndarray
    achieved_quat: np.ndarray
    age_rows: np.ndarray
    target_age_s: np.ndarray
    target_rows: np.ndarray
    target_pos: np.ndarray
    target_quat: np.ndarray
    state_rows: list[int]
    states: list[str]
    min_distance: np.ndarray = dataclasses.field(default_factory=lambda: np.empty(0))
    """(N,) the closest collision pair's distance [m], NaN without collision avoidance."""

    def __len__(self) -> int:
        return int(self.tick.shape[0])

    @property
    def last_state(self) -> str | None:
        """State of the last row (None when empty)."""
        return self.states[-1] if self.states else None


def columns_from_ticks(
    records: list[tuple[Any, ...]],
    previous_state: str | None = None,
    previous_cond: float = math.nan,
) -> SessionColumns:
    """Turn the tick records of ONE session (oldest first) into columns.

    Args:
        records: non-empty list of tick records (:data:`TICK_FIELDS`) sharing one header.
        previous_state: the state of the last record of the previous batch, so that a state is
            reported only when it changes.
        previous_cond: the condition number of the last record of the previous batch (a record
            whose ``cond`` is None repeats it).

    Raises:
        ValueError: if ``records`` is empty, mixes sessions, or a record has the wrong length or
            values of the wrong shape (the message names the field).

    """
    if not records:
        raise ValueError("columns_from_ticks needs at least one record")
    width = len(TICK_FIELDS)
    if any(len(r) not in (width, _MIN_D) for r in records):  # min_distance may be left off
        raise ValueError(f"a tick record is a tuple of {width} values {list(TICK_FIELDS)}")
    header = records[0][0]
    if any(r[0] is not header for r in records):
        raise ValueError("columns_from_ticks got records of more than one session")
    n_rows = len(records)
    names = [str(x) for x in header.joint_names]
    n = len(names)

    def field(name: str) -> list[Any]:
        i = _F[name]
        return [r[i] for r in records]

    def scalars(name: str, dtype: type = np.float64) -> np.ndarray:
        try:
            return np.fromiter(field(name), dtype=dtype, count=n_rows)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"tick records: '{name}' must be a number in every record") from exc

    def errors(name: str) -> np.ndarray:
        try:
            return np.fromiter(
                (math.nan if v is None else v for v in field(name)), dtype=np.float64, count=n_rows
            )
        except (TypeError, ValueError) as exc:
            raise ValueError(f"tick records: '{name}' must be a number or None") from exc

    def joints(name: str) -> np.ndarray:
        try:
            arr = np.array(field(name), dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"tick records: '{name}' must be a list of {n} numbers") from exc
        if arr.shape != (n_rows, n):
            raise ValueError(f"tick records: '{name}' must have {n} values {names} in every record")
        return arr

    t = (scalars("now_ns", np.int64) - int(header.opened_ns)) / 1e9
    lateness = scalars("lateness_ns", np.int64) / 1e9

    cond = np.empty(n_rows)
    last = float(previous_cond)
    condition = header.condition
    for i, v in enumerate(field("cond")):
        if v is None:
            pass
        elif isinstance(v, bytes | bytearray):
            # A writable C-contiguous copy: the same array type the session passes to the kernel.
            jac = np.frombuffer(v, dtype=np.float64).reshape(6, -1).copy()
            if jac.shape[1] != n:
                raise ValueError(f"tick records: 'cond' Jacobian must be (6, {n})")
            last = float(condition(jac))
        else:
            last = float(v)
        cond[i] = last

    quaternion = header.quaternion
    achieved_pos = np.empty((n_rows, 3))
    achieved_quat = np.empty((n_rows, 4))
    poses = field("achieved")
    raw = [i for i, a in enumerate(poses) if type(a) is tuple]
    try:
        if raw:  # (R bytes, p bytes): one buffer each for the whole batch
            rots = np.frombuffer(b"".join([poses[i][0] for i in raw]), dtype=np.float64)
            # A writable C-contiguous copy: the array type the session passes to the kernel.
            rots = rots.reshape(len(raw), 3, 3).copy()
            pos = np.frombuffer(b"".join([poses[i][1] for i in raw]), dtype=np.float64)
            achieved_pos[raw] = pos.reshape(len(raw), 3)
            achieved_quat[raw] = [quaternion(r) for r in rots]
        if len(raw) < n_rows:  # pin.SE3 poses
            done = set(raw)
            for i, a in enumerate(poses):
                if i not in done:
                    achieved_pos[i] = a.translation
                    achieved_quat[i] = quaternion(a.rotation)
    except (AttributeError, TypeError, ValueError, IndexError) as exc:
        raise ValueError(
            "tick records: 'achieved' must be (R bytes, p bytes) or a pin.SE3"
        ) from exc

    ages = field("target_age_s")
    age_rows = [i for i, a in enumerate(ages) if a is not None]
    targets = field("target")
    target_rows = [i for i, tg in enumerate(targets) if tg is not None]
    try:
        positions = [targets[i].position for i in target_rows]
        orientations = [targets[i].orientation for i in target_rows]
        target_pos = np.array(positions, dtype=np.float64).reshape(len(target_rows), 3)
        target_quat = np.array(orientations, dtype=np.float64).reshape(len(target_rows), 4)
    except (AttributeError, TypeError, ValueError) as exc:
        raise ValueError(
            "tick records: 'target' must have position [x, y, z] and orientation "
            "[qx, qy, qz, qw] (or be None)"
        ) from exc

    state_rows: list[int] = []
    states: list[str] = []
    last_state = previous_state
    for i, st in enumerate(field("state")):
        if st != last_state:
            state_rows.append(i)
            states.append(str(st))
            last_state = st

    return SessionColumns(
        session=str(header.session),
        model=str(header.model),
        tip=str(header.tip),
        joint_names=names,
        tick=scalars("tick", np.int64),
        t=t,
        stamp_ns=scalars("stamp_ns", np.int64),
        pos_err=errors("pos_err"),
        rot_err=errors("rot_err"),
        lateness_s=lateness,
        cond=cond,
        q=joints("q"),
        dq=joints("dq"),
        achieved_pos=achieved_pos,
        achieved_quat=achieved_quat,
        age_rows=np.asarray(age_rows, dtype=np.int64),
        target_age_s=np.array([ages[i] for i in age_rows], dtype=np.float64),
        target_rows=np.asarray(target_rows, dtype=np.int64),
        target_pos=target_pos,
        target_quat=target_quat,
        state_rows=state_rows,
        states=states,
        min_distance=np.fromiter(
            (math.nan if len(r) <= _MIN_D or r[_MIN_D] is None else r[_MIN_D] for r in records),
            dtype=np.float64,
            count=n_rows,
        ),
    )


def group_ticks_by_session(
    records: list[tuple[Any, ...]],
) -> tuple[dict[str, list[tuple[Any, ...]]], int]:
    """Split drained tick records into per-session lists (by header), keeping each one's order.

    Returns:
        The lists by session id, and the number of records skipped because they are not a tuple
        whose first item is a header with ``.session``.

    """
    out: dict[str, list[tuple[Any, ...]]] = {}
    bad = 0
    for r in records:
        try:
            sid = str(r[0].session)
        except (AttributeError, IndexError, KeyError, TypeError):
            bad += 1
            continue
        out.setdefault(sid, []).append(r)
    return out, bad
