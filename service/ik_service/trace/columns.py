"""The control loop's side of tracing: a bounded row buffer and the row -> column conversion.

Pure Python and numpy (no rerun): the session loop hands one row per tick to
:meth:`RowBuffer.append`, which only stores a reference under a lock (O(1), no allocation beyond
the list slot). The logger thread drains the buffer every 50-100 ms and turns the rows of one
session into numpy columns with :func:`columns_from_rows`, which the Rerun adapter sends with
``send_columns``.

A row is a dict with exactly the keys of :data:`ROW_KEYS` (see the session loop); the buffer takes
ownership of it, so the caller must not mutate a row after handing it over.

To keep the tick cheap, two values may be handed over unprocessed (the logger thread converts
them): ``cond`` may be the Jacobian itself (a (6, n) array: the condition number
``sigma_max / sigma_min`` is computed in a batched SVD), and ``target`` / ``achieved`` may be
``pin.SE3`` copies instead of ``{"position", "orientation"}`` dicts.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

ROW_KEYS = (
    "session",
    "model",
    "tick",
    "t",
    "stamp_ns",
    "state",
    "pos_err",
    "rot_err",
    "q",
    "dq",
    "joint_names",
    "lateness_s",
    "target_age_s",
    "cond",
    "target",
    "achieved",
    "tip",
)
"""Keys of a session tick row (the contract with the session loop)."""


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

    def __len__(self) -> int:
        return int(self.tick.shape[0])

    @property
    def last_state(self) -> str | None:
        """State of the last row (None when empty)."""
        return self.states[-1] if self.states else None


def _pose_arrays(poses: list[Any]) -> tuple[np.ndarray, np.ndarray]:
    """Positions (K, 3) and quaternions x, y, z, w (K, 4) of pose dicts or ``pin.SE3`` objects."""
    if not poses:
        return np.empty((0, 3)), np.empty((0, 4))
    if all(isinstance(p, dict) for p in poses):
        pos = np.array([p["position"] for p in poses], dtype=np.float64).reshape(len(poses), 3)
        quat = np.array([p["orientation"] for p in poses], dtype=np.float64).reshape(len(poses), 4)
        return pos, quat
    pos = np.empty((len(poses), 3))
    quat = np.empty((len(poses), 4))
    for i, p in enumerate(poses):
        if isinstance(p, dict):
            pos[i], quat[i] = p["position"], p["orientation"]
        else:  # a pinocchio SE3 (or anything with .translation and a 3x3 .rotation)
            pos[i] = np.asarray(p.translation)
            quat[i] = pin.Quaternion(np.asarray(p.rotation)).coeffs()
    return pos, quat


def _conditions(values: list[Any]) -> np.ndarray:
    """Condition numbers from numbers, or from Jacobians (sigma_max / sigma_min, batched SVD)."""
    out = np.empty(len(values))
    mats: list[int] = []
    for i, v in enumerate(values):
        if v is None:
            out[i] = math.nan
        elif np.ndim(v) == 0:
            out[i] = float(v)
        else:
            mats.append(i)
    if mats:
        stack = np.asarray([values[i] for i in mats], dtype=np.float64)
        if stack.ndim != 3:
            raise ValueError("trace rows: 'cond' must be a number or a Jacobian (6, n)")
        sv = np.linalg.svd(stack, compute_uv=False)
        with np.errstate(divide="ignore"):
            out[mats] = sv[:, 0] / sv[:, -1]
    return out


def columns_from_rows(
    rows: list[dict[str, Any]], previous_state: str | None = None
) -> SessionColumns:
    """Turn the rows of ONE session (oldest first) into columns.

    Args:
        rows: non-empty list of rows of the same session.
        previous_state: the state of the last row of the previous batch, so that a state is
            reported only when it changes.

    Raises:
        ValueError: if ``rows`` is empty, mixes sessions, or a row misses a key or has values of
            the wrong shape (the message names the key).

    """
    if not rows:
        raise ValueError("columns_from_rows needs at least one row")
    first = rows[0]
    missing = [k for k in ROW_KEYS if k not in first]
    if missing:
        raise ValueError(
            f"a trace row misses the keys {missing}; a row has the keys {list(ROW_KEYS)}"
        )
    session = str(first["session"])
    if any(r["session"] != session for r in rows):
        raise ValueError("columns_from_rows got rows of more than one session")
    n_rows = len(rows)
    names = [str(x) for x in first["joint_names"]]

    def scalars(key: str, dtype: type = np.float64) -> np.ndarray:
        try:
            return np.fromiter((r[key] for r in rows), dtype=dtype, count=n_rows)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"trace rows: '{key}' must be a number in every row") from exc

    def joints(key: str) -> np.ndarray:
        try:
            arr = np.array([r[key] for r in rows], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"trace rows: '{key}' must be a list of {len(names)} numbers") from exc
        if arr.shape != (n_rows, len(names)):
            raise ValueError(
                f"trace rows: '{key}' must have {len(names)} values {names} in every row"
            )
        return arr

    age_rows = [i for i, r in enumerate(rows) if r["target_age_s"] is not None]
    target_rows = [i for i, r in enumerate(rows) if r["target"] is not None]
    try:
        achieved_pos, achieved_quat = _pose_arrays([r["achieved"] for r in rows])
        target_pos, target_quat = _pose_arrays([rows[i]["target"] for i in target_rows])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(
            "trace rows: 'target' and 'achieved' must be {'position': [x, y, z], "
            "'orientation': [qx, qy, qz, qw]} ('target' may be None)"
        ) from exc

    state_rows: list[int] = []
    states: list[str] = []
    last = previous_state
    for i, r in enumerate(rows):
        s = str(r["state"])
        if s != last:
            state_rows.append(i)
            states.append(s)
            last = s

    return SessionColumns(
        session=session,
        model=str(first["model"]),
        tip=str(first["tip"]),
        joint_names=names,
        tick=scalars("tick", np.int64),
        t=scalars("t"),
        stamp_ns=scalars("stamp_ns", np.int64),
        pos_err=scalars("pos_err"),
        rot_err=scalars("rot_err"),
        lateness_s=scalars("lateness_s"),
        cond=_conditions([r["cond"] for r in rows]),
        q=joints("q"),
        dq=joints("dq"),
        achieved_pos=achieved_pos,
        achieved_quat=achieved_quat,
        age_rows=np.asarray(age_rows, dtype=np.int64),
        target_age_s=np.array([rows[i]["target_age_s"] for i in age_rows], dtype=np.float64),
        target_rows=np.asarray(target_rows, dtype=np.int64),
        target_pos=target_pos,
        target_quat=target_quat,
        state_rows=state_rows,
        states=states,
    )


def group_by_session(rows: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Split a drained batch into per-session lists, keeping each session's order."""
    out: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        out.setdefault(str(r.get("session")), []).append(r)
    return out
