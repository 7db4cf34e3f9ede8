"""Numpy columns sent to Rerun: the one module that knows how Rerun stores a time series.

Every time series, pose, trail, text line and joint transform of a trace goes through these
functions, built on the SDK's public column API: ``rr.send_columns`` with ``rr.TimeColumn``
index columns and component columns, ``rr.components.<Component>Batch(data)`` described by its
archetype's descriptor (``rr.Scalars.descriptor_scalars()``, ...) and partitioned into rows: the
same columns as the archetypes' ``.columns()``, without their per-call validation of every
optional field. A recording holds them as Arrow chunks, one per call: an entity's rows of one
flush. A batch of N rows has an :class:`Index`, its time points on one or more timelines; an
entity that has no value at some rows (no target yet, 3D drawn at a lower rate) is sent at the
subset ``index.at(rows)``.

Each call sends one entity and then yields the interpreter (:func:`yield_gil`), so that a tick
thread waiting while the logger thread flushes waits for one call, not for the whole flush.
Calls are strict: a column the SDK rejects raises (``ValueError``, ``TypeError``) rather than
logging a warning and dropping the data.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.urdf as rru


def yield_gil() -> None:
    """Let a waiting thread (a tick) take the interpreter now rather than at the switch interval."""
    time.sleep(0)


def _int64(values: np.ndarray | Sequence[int]) -> np.ndarray:
    return np.asarray(values, dtype=np.int64).reshape(-1)


@dataclass(frozen=True)
class Index:
    """Time points of N rows on one or more timelines (each array of shape (N,)).

    Attributes:
        sequences: timeline -> sequence numbers (``tick``, ``request``, ``iteration``, ...).
        durations_ns: timeline -> durations [ns] (``session_time``).
        timestamps_ns: timeline -> wall-clock stamps [ns since the Unix epoch] (``time``).

    """

    sequences: dict[str, np.ndarray] = field(default_factory=dict)
    durations_ns: dict[str, np.ndarray] = field(default_factory=dict)
    timestamps_ns: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        lengths = {len(v) for d in self._parts() for v in d.values()}
        if len(lengths) != 1:
            raise ValueError(f"an Index needs timelines of one common length, got {lengths}")

    @staticmethod
    def of(
        sequences: dict[str, np.ndarray | Sequence[int]] | None = None,
        durations_ns: dict[str, np.ndarray | Sequence[int]] | None = None,
        timestamps_ns: dict[str, np.ndarray | Sequence[int]] | None = None,
    ) -> Index:
        """Build an index from integer arrays or sequences (converted to int64)."""
        return Index(
            {k: _int64(v) for k, v in (sequences or {}).items()},
            {k: _int64(v) for k, v in (durations_ns or {}).items()},
            {k: _int64(v) for k, v in (timestamps_ns or {}).items()},
        )

    def _parts(self) -> tuple[dict[str, np.ndarray], ...]:
        return self.sequences, self.durations_ns, self.timestamps_ns

    def __len__(self) -> int:
        for d in self._parts():
            for v in d.values():
                return len(v)
        return 0

    def at(self, rows: np.ndarray) -> Index:
        """The time points of the given rows (an index array)."""
        s, d, t = ({k: v[rows] for k, v in part.items()} for part in self._parts())
        return Index(s, d, t)

    def repeat(self, k: int) -> Index:
        """Every time point ``k`` times in a row (for entities with ``k`` rows per time point)."""
        s, d, t = ({n: np.repeat(v, k) for n, v in part.items()} for part in self._parts())
        return Index(s, d, t)

    @functools.cached_property
    def columns(self) -> list[rr.TimeColumn]:
        """The index columns for ``rr.send_columns``."""
        out = [rr.TimeColumn(k, sequence=v) for k, v in self.sequences.items()]
        out += [
            rr.TimeColumn(k, duration=v.astype("timedelta64[ns]"))
            for k, v in self.durations_ns.items()
        ]
        out += [
            rr.TimeColumn(k, timestamp=v.astype("datetime64[ns]"))
            for k, v in self.timestamps_ns.items()
        ]
        return out


_SCALARS = rr.Scalars.descriptor_scalars()
_TEXT = rr.TextLog.descriptor_text()
_LEVEL = rr.TextLog.descriptor_level()
_TRANSLATION = rr.Transform3D.descriptor_translation()
_QUATERNION = rr.Transform3D.descriptor_quaternion()
_PARENT = rr.Transform3D.descriptor_parent_frame()
_CHILD = rr.Transform3D.descriptor_child_frame()
_STRIPS = rr.LineStrips3D.descriptor_strips()


def _send(
    rec: rr.RecordingStream, entity: str, index: Index, columns: list[rr.ComponentColumn]
) -> None:
    rr.send_columns(entity, indexes=index.columns, columns=columns, recording=rec, strict=True)
    yield_gil()


def send_scalars(rec: rr.RecordingStream, entity: str, index: Index, values: np.ndarray) -> None:
    """Send a Scalars series: ``values`` (N,) (one line) or (N, k) (k lines, one per column)."""
    n = len(index)
    vals = np.asarray(values, dtype=np.float64).reshape(n, -1)
    column = rr.components.ScalarBatch(vals.ravel()).described(_SCALARS)
    _send(rec, entity, index, [column.partition(np.full(n, vals.shape[1]))])


def send_texts(
    rec: rr.RecordingStream, entity: str, index: Index, texts: Sequence[str], levels: Sequence[str]
) -> None:
    """Send a TextLog: one line per row, with its level (``INFO``, ``WARN``, ...)."""
    columns = [
        rr.components.TextBatch(list(texts)).described(_TEXT).partition(),
        rr.components.TextLogLevelBatch(list(levels)).described(_LEVEL).partition(),
    ]
    _send(rec, entity, index, columns)


def send_transforms(
    rec: rr.RecordingStream,
    entity: str,
    index: Index,
    translations: np.ndarray,
    quaternions: np.ndarray,
    parent: str | Sequence[str] | pa.Array,
    child: str | Sequence[str] | pa.Array,
) -> None:
    """Send Transform3D rows ``parent -> child``: translations (N, 3) [m], quaternions (N, 4).

    Quaternions are x, y, z, w. ``parent`` and ``child`` are named frames: one name for every
    row, or one per row.
    """
    n = len(index)
    parents = [parent] * n if isinstance(parent, str) else parent
    children = [child] * n if isinstance(child, str) else child
    trans = np.asarray(translations, dtype=np.float64).reshape(n, 3)
    quat = np.asarray(quaternions, dtype=np.float64).reshape(n, 4)
    columns = [
        rr.components.Translation3DBatch(trans).described(_TRANSLATION).partition(),
        rr.components.RotationQuatBatch(quat).described(_QUATERNION).partition(),
        rr.components.TransformFrameIdBatch(parents).described(_PARENT).partition(),
        rr.components.TransformFrameIdBatch(children).described(_CHILD).partition(),
    ]
    _send(rec, entity, index, columns)


def send_strips(
    rec: rr.RecordingStream, entity: str, index: Index, strips: Sequence[np.ndarray]
) -> None:
    """Send LineStrips3D: one strip, an array (k_i, 3) of points [m], per row."""
    pts = [np.asarray(s, dtype=np.float64).reshape(-1, 3) for s in strips]
    column = rr.components.LineStrip3DBatch(pts).described(_STRIPS)
    _send(rec, entity, index, [column.partition()])


def send_joint_transforms(
    rec: rr.RecordingStream,
    entity: str,
    index: Index,
    tree: rru.UrdfTree,
    names: Sequence[str],
    values: np.ndarray,
) -> None:
    """Send the transforms of URDF joints at N configurations, all on one entity.

    The SDK's URDF joint model (``UrdfTree.compute_joint_transform_batches``) turns each joint
    value into the transform ``parent link -> child link`` (origin times the joint's motion;
    radians for revolute, metres for prismatic joints, not clamped to the limits); row
    ``k * J + j`` is joint ``names[j]`` at time point ``k``.

    Args:
        rec: the recording.
        entity: entity path of the transforms.
        index: the N time points.
        tree: the loaded URDF (frame names carry its prefix).
        names: the J joint names, in the column order of ``values``.
        values: (N, J) joint values.

    """
    n, n_j = values.shape
    if n == 0 or n_j == 0:
        return
    offsets = pa.array(np.arange(0, n * n_j + 1, n_j, dtype=np.int32))
    batches = tree.compute_joint_transform_batches(
        pa.ListArray.from_arrays(offsets, pa.array(list(names) * n, pa.utf8())),
        pa.ListArray.from_arrays(offsets, pa.array(np.ascontiguousarray(values).ravel())),
        clamp=False,
    )
    flat = batches.flatten()
    yield_gil()
    send_transforms(
        rec,
        entity,
        index.repeat(n_j),
        flat.field("translation").flatten().to_numpy().reshape(-1, 3),
        flat.field("quaternion").flatten().to_numpy().reshape(-1, 4),
        flat.field("parent_frame"),
        flat.field("child_frame"),
    )
