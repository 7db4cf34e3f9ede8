"""Registered models on disk: one record per model, written atomically, checked when read.

Layout of a data directory (``ik-service --data-dir DIR``)::

    DIR/lock              held (flock) by the one service instance using DIR
    DIR/loading           the id of the stored model being built in-process at start, if any
    DIR/models/<id>.json  one record per model id (:mod:`ik_service.wire.records`)

At most :data:`MAX_UNREGISTERED` ``unregistered`` records are kept. Writes go to a temporary file
in the same directory, are fsynced, renamed over the record and the directory is fsynced, so a
crash leaves the old record or the new one, never a mix. Reading skips, with one log line each,
leftover temporary files (deleted), records that are not valid JSON (a truncated file), whose hash
does not match their registration, or whose name does not match their model; nothing read is
served before the service has validated it again (:mod:`ik_service.wire.registrations`).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import re
import secrets
import threading
from collections.abc import Callable
from pathlib import Path

from ik_service.wire.records import BadRecord, Record, rank

log = logging.getLogger("ik_service.wire.store")

MAX_UNREGISTERED = 1000
"""Most ``unregistered`` records kept (the oldest are deleted first)."""
_RECORD = re.compile(r"^([a-z0-9_-]{1,64})\.json$")
_FAULT = "IK_SERVICE_TEST_FAULT"
"""Environment variable naming a fault to inject (tests only): ``kill-before-rename``."""


class StoreError(Exception):
    """The data directory cannot be used (locked by another instance, unwritable, full)."""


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
            gone.sort(key=rank)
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
        write_atomic(folder, record.model, data, _fault_before_rename)

    def _delete(self, model: str) -> None:
        assert self.directory is not None
        folder = self.directory / "models"
        with contextlib.suppress(OSError):
            (folder / f"{model}.json").unlink()
            _fsync_dir(folder)


def _fault_before_rename() -> None:
    if os.environ.get(_FAULT) == "kill-before-rename":
        os.kill(os.getpid(), 9)  # a crash between the write and the rename (tests)


def write_atomic(
    folder: Path, name: str, data: bytes, before_rename: Callable[[], None] | None = None
) -> None:
    """Write ``folder/<name>.json`` atomically: a temporary file, fsync, rename, directory fsync.

    A crash leaves the old file or the new one, never a mix; a leftover temporary file is
    ``.<name>.<pid>.<hex>.tmp``.
    """
    tmp = folder / f".{name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        with os.fdopen(fd, "wb", closefd=True) as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if before_rename is not None:
            before_rename()
        os.replace(tmp, folder / f"{name}.json")
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    _fsync_dir(folder)


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


__all__ = [
    "MAX_UNREGISTERED",
    "Store",
    "StoreError",
    "write_atomic",
]
