"""Registered models on disk: one record per model, written atomically, checked when read.

Layout of a data directory (``ik-service --data-dir DIR``)::

    DIR/lock              held (flock) by the one service instance using DIR
    DIR/loading           the id of the stored model being built in-process at start, if any
    DIR/models/<id>.json  one record per model id

A record is a JSON object::

    {"format": 1, "model": id, "state": "registered" | "unregistered", "stamp_ns": int,
     "sha256": hex | null, "registration": {urdf, tip, tips, lock, description} | null,
     "checked": {"build_memory_mb": int, "build_timeout_s": float} | null}

``sha256`` is the SHA-256 of the canonical registration (:meth:`Registration.canonical`: the
five fields as compact JSON with sorted keys, ASCII only, ``lock`` sorted). ``stamp_ns`` is the
wall-clock time [ns] at which the accepting instance registered or unregistered the model; between
two records of one id the newer wins (:func:`newest`). An ``unregistered`` record (no
registration) keeps an instance that restarts with an old copy from bringing the model back; at
most :data:`MAX_UNREGISTERED` are kept. ``checked`` names the caps of the capped child build
(``ik_service.wire.builder``) the registration passed on this instance; it is never sent to other
instances.

Writes go to a temporary file in the same directory, are fsynced, renamed over the record and the
directory is fsynced, so a crash leaves the old record or the new one, never a mix. Reading skips,
with one log line each, leftover temporary files (deleted), records that are not valid JSON (a
truncated file), whose hash does not match their registration, or whose name does not match their
model; nothing read is served before the service has validated it again (``wire/service.py``).
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import json
import logging
import os
import re
import secrets
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger("ik_service.wire.store")

FORMAT = 1
"""Version of the record format."""
MAX_UNREGISTERED = 1000
"""Most ``unregistered`` records kept (the oldest are deleted first)."""
_RECORD = re.compile(r"^([a-z0-9_-]{1,64})\.json$")
_FAULT = "IK_SERVICE_TEST_FAULT"
"""Environment variable naming a fault to inject (tests only): ``kill-before-rename``."""


class StoreError(Exception):
    """The data directory cannot be used (locked by another instance, unwritable, full)."""


class BadRecord(ValueError):
    """A record that is not what this module writes (reason in the message)."""


@dataclass(frozen=True)
class Registration:
    """The content of a register request that defines a model (canonical form).

    Attributes:
        urdf: URDF text.
        tip: default tip frame.
        tips: further tip frames, in the order given.
        lock: joints locked at neutral, sorted (their order does not matter).
        description: one line for listings.
    """

    urdf: str
    tip: str
    tips: tuple[str, ...] = ()
    lock: tuple[str, ...] = ()
    description: str = ""

    @classmethod
    def of(cls, request: Mapping[str, Any]) -> Registration:
        """The registration of a (schema-checked) register request or stored registration."""
        return cls(
            urdf=str(request["urdf"]),
            tip=str(request["tip"]),
            tips=tuple(str(t) for t in request.get("tips") or ()),
            lock=tuple(sorted(str(j) for j in request.get("lock") or ())),
            description=str(request.get("description") or ""),
        )

    def request(self) -> dict[str, Any]:
        """The register request fields (without ``v``)."""
        return {
            "urdf": self.urdf,
            "tip": self.tip,
            "tips": list(self.tips),
            "lock": list(self.lock),
            "description": self.description,
        }

    def canonical(self) -> bytes:
        """Compact JSON of :meth:`request`, sorted keys, ASCII only: what :attr:`sha256` hashes."""
        text = json.dumps(self.request(), sort_keys=True, separators=(",", ":"), ensure_ascii=True)
        return text.encode("ascii")

    @functools.cached_property
    def sha256(self) -> str:
        """SHA-256 of :meth:`canonical` (hex)."""
        return hashlib.sha256(self.canonical()).hexdigest()


@dataclass(frozen=True)
class BuildCaps:
    """The caps of the child build a registration passed (``Limits`` fields of the same name)."""

    build_memory_mb: int
    build_timeout_s: float

    def within(self, limits: Any) -> bool:
        """True if a build under these caps proves as much as one under ``limits``' caps."""
        return (
            self.build_memory_mb <= limits.build_memory_mb
            and self.build_timeout_s <= limits.build_timeout_s
        )

    @classmethod
    def of(cls, limits: Any) -> BuildCaps:
        """The caps of ``limits`` (a ``Limits``)."""
        return cls(int(limits.build_memory_mb), float(limits.build_timeout_s))


@dataclass(frozen=True)
class Record:
    """What an instance holds for one model id: its registration, or that it was unregistered.

    Attributes:
        model: model id.
        stamp_ns: when the accepting instance registered or unregistered it [ns since the epoch].
        registration: the registration, or None when the model was unregistered.
        checked: caps of the child build it passed on this instance (None: not known to).
    """

    model: str
    stamp_ns: int
    registration: Registration | None = None
    checked: BuildCaps | None = None

    @property
    def registered(self) -> bool:
        """True for a registered model (False: it was unregistered)."""
        return self.registration is not None

    @property
    def sha256(self) -> str | None:
        """The registration's hash (None when unregistered)."""
        return None if self.registration is None else self.registration.sha256

    def to_wire(self) -> dict[str, Any]:
        """The record's fields as sent to other instances (``definition_reply.json``)."""
        return {
            "model": self.model,
            "state": "registered" if self.registered else "unregistered",
            "stamp_ns": self.stamp_ns,
            "sha256": self.sha256,
            "registration": None if self.registration is None else self.registration.request(),
        }

    def to_json(self) -> dict[str, Any]:
        """The record as stored (:meth:`to_wire` plus ``format`` and ``checked``)."""
        caps = self.checked
        return {
            "format": FORMAT,
            **self.to_wire(),
            "checked": None if caps is None else {
                "build_memory_mb": caps.build_memory_mb,
                "build_timeout_s": caps.build_timeout_s,
            },
        }  # fmt: skip

    @classmethod
    def from_wire(cls, data: Any, model: str | None = None, trust: bool = False) -> Record:
        """Parse a stored record (``trust``: keep its ``checked``) or a definition reply.

        Args:
            data: the decoded JSON object or reply map.
            model: the id it must carry (from its file name or key), or None.
            trust: keep ``checked`` (only for records this instance wrote).

        Raises:
            BadRecord: a missing or mistyped field, another model id, or a hash that does not
                match the registration.
        """
        if not isinstance(data, dict):
            raise BadRecord("not a JSON object")
        if trust and data.get("format") != FORMAT:
            raise BadRecord(f"format {data.get('format')!r}, expected {FORMAT}")
        mid = data.get("model")
        if not isinstance(mid, str) or (model is not None and mid != model):
            raise BadRecord(f"model {mid!r} does not match its name {model!r}")
        stamp = data.get("stamp_ns")
        if not isinstance(stamp, int) or isinstance(stamp, bool) or stamp < 0:
            raise BadRecord(f"stamp_ns {stamp!r} is not a non-negative integer")
        state = data.get("state")
        raw = data.get("registration")
        if state == "unregistered" and raw is None:
            return cls(mid, stamp)
        if state != "registered" or not isinstance(raw, dict):
            raise BadRecord(f"state {state!r} with registration of type {type(raw).__name__}")
        try:
            reg = Registration.of(_typed(raw))
        except (KeyError, TypeError) as exc:
            raise BadRecord(f"registration: {exc}") from None
        if data.get("sha256") != reg.sha256:
            raise BadRecord(
                f"sha256 {data.get('sha256')!r} does not match its registration ({reg.sha256})"
            )
        checked = None
        caps = data.get("checked")
        if trust and isinstance(caps, dict):
            try:
                checked = BuildCaps(int(caps["build_memory_mb"]), float(caps["build_timeout_s"]))
            except (KeyError, TypeError, ValueError):
                checked = None
        return cls(mid, stamp, reg, checked)


def _typed(raw: dict[str, Any]) -> dict[str, Any]:
    """``raw`` if its fields have the register request's types, else TypeError."""
    if not (isinstance(raw.get("urdf"), str) and isinstance(raw.get("tip"), str)):
        raise TypeError("urdf and tip must be strings")
    for name in ("tips", "lock"):
        items = raw.get(name, [])
        if not (isinstance(items, list) and all(isinstance(x, str) for x in items)):
            raise TypeError(f"{name} must be a list of strings")
    if not isinstance(raw.get("description", ""), str):
        raise TypeError("description must be a string")
    return raw


def newest(records: Iterable[Record]) -> dict[str, Record]:
    """Per model id, the record that wins: the newest ``stamp_ns``.

    Ties go to a registration over an unregistration, then to the larger hash, so every instance
    picks the same record from the same set, in any order.
    """
    out: dict[str, Record] = {}
    for r in records:
        held = out.get(r.model)
        if held is None or _rank(r) > _rank(held):
            out[r.model] = r
    return out


def _rank(r: Record) -> tuple[int, bool, str]:
    return (r.stamp_ns, r.registered, r.sha256 or "")


class Store:
    """The records of one instance: in memory, and in a data directory unless that is None.

    Thread-safe. :meth:`open` before anything else, :meth:`close` at the end.

    Args:
        directory: the data directory (created if missing), or None to keep records in memory
            only (nothing survives a restart).
        max_bytes: largest record file read [bytes] (larger ones are skipped).
    """

    def __init__(self, directory: str | Path | None, max_bytes: int = 64 << 20) -> None:
        self.directory = None if directory is None else Path(directory).expanduser()
        self.max_bytes = max_bytes
        self._records: dict[str, Record] = {}
        self._lock = threading.Lock()
        self._lock_fd: int | None = None
        self.suspect: str | None = None
        """The model a previous run was building in-process when it died, if any."""

    # -- life cycle ------------------------------------------------------------------------------

    def open(self) -> list[Record]:
        """Lock the directory, delete leftover temporary files, read every record.

        Returns:
            The records read (registered and unregistered), sorted by model id.

        Raises:
            StoreError: the directory cannot be created or written, or another instance uses it.
        """
        if self.directory is None:
            return []
        models = self.directory / "models"
        try:
            models.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.directory / "lock", os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StoreError(f"cannot use data dir {self.directory}: {exc}") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            other = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise StoreError(
                f"data dir {self.directory} is in use by another ik-service (pid {other}); give "
                "each instance its own --data-dir (instances share models over zenoh)"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._lock_fd = fd
        marker = self.directory / "loading"
        with contextlib.suppress(OSError):
            self.suspect = marker.read_text().strip() or None
        found: dict[str, Record] = {}
        for path in sorted(models.iterdir()):
            record = self._read(path)
            if record is not None:
                found[record.model] = record
        with self._lock:
            self._records = found
        return [found[k] for k in sorted(found)]

    def close(self) -> None:
        """Release the directory's lock."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def _read(self, path: Path) -> Record | None:
        name = path.name
        if name.endswith(".tmp"):
            log.warning("data dir: deleting an unfinished write", extra={"path": str(path)})
            with contextlib.suppress(OSError):
                path.unlink()
            return None
        match = _RECORD.match(name)
        why = None
        if match is None or not path.is_file():
            why = "not a record file name (<model id>.json)"
        else:
            try:
                size = path.stat().st_size
                if size > self.max_bytes:
                    raise BadRecord(f"{size} bytes is over the limit of {self.max_bytes}")
                data = json.loads(path.read_bytes())
                return Record.from_wire(data, match.group(1), trust=True)
            except (OSError, ValueError) as exc:  # BadRecord and JSONDecodeError are ValueErrors
                why = f"{type(exc).__name__}: {exc}"
        log.error("data dir: record skipped, not loaded", extra={"path": str(path), "reason": why})
        return None

    # -- access ----------------------------------------------------------------------------------

    def get(self, model: str) -> Record | None:
        """The record of a model id (registered or unregistered), or None."""
        with self._lock:
            return self._records.get(model)

    def records(self) -> list[Record]:
        """Every record held, sorted by model id."""
        with self._lock:
            return [self._records[k] for k in sorted(self._records)]

    def put(self, record: Record) -> None:
        """Store a record (atomically on disk first, then in memory).

        Raises:
            StoreError: the record could not be written (the previous one is unchanged).
        """
        if self.directory is not None:
            try:
                self._write(record)
            except OSError as exc:
                raise StoreError(
                    f"cannot store model '{record.model}' in {self.directory}: {exc}"
                ) from exc
        with self._lock:
            self._records[record.model] = record
            gone = [r for r in self._records.values() if not r.registered]
            gone.sort(key=_rank)
            drop = gone[: max(0, len(gone) - MAX_UNREGISTERED)]
            for r in drop:
                del self._records[r.model]
        if self.directory is not None:
            for r in drop:
                self._delete(r.model)

    def mark_loading(self, model: str | None) -> None:
        """Name the stored model about to be built in-process (None: done).

        A run that dies while building it leaves the name behind (:attr:`suspect`), so that the
        next run builds that model in the capped child process first.
        """
        if self.directory is None:
            return
        marker = self.directory / "loading"
        with contextlib.suppress(OSError):
            if model is None:
                marker.unlink(missing_ok=True)
            else:
                marker.write_text(model)

    # -- files -----------------------------------------------------------------------------------

    def _write(self, record: Record) -> None:
        assert self.directory is not None
        folder = self.directory / "models"
        data = json.dumps(record.to_json(), ensure_ascii=True, indent=1).encode("ascii")
        tmp = folder / f".{record.model}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        try:
            with os.fdopen(fd, "wb", closefd=True) as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            if os.environ.get(_FAULT) == "kill-before-rename":
                os.kill(os.getpid(), 9)  # a crash between the write and the rename (tests)
            os.replace(tmp, folder / f"{record.model}.json")
        except BaseException:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise
        _fsync_dir(folder)

    def _delete(self, model: str) -> None:
        assert self.directory is not None
        folder = self.directory / "models"
        with contextlib.suppress(OSError):
            (folder / f"{model}.json").unlink()
            _fsync_dir(folder)


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


__all__ = [
    "MAX_UNREGISTERED",
    "BadRecord",
    "BuildCaps",
    "Record",
    "Registration",
    "Store",
    "StoreError",
    "newest",
]
