"""Service configuration: a TOML file, then command-line flags on top."""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from ik_contract.robotfile import model_id_of

from ik_service.errors import InvalidOptions
from ik_service.models.urdf import UrdfLimits


@dataclass
class Limits:
    """Limits that keep one request from hurting the others.

    Attributes:
        queue_size: requests waiting for a worker before new requests get BUSY (a batch is one).
        max_payload_bytes: largest request payload [bytes].
        max_batch: most targets in one solve request.
        max_urdf_bytes: largest URDF text in a register request [bytes].
        max_models: most models held (presets plus registered ones).
        max_timeout_ms: largest ``timeout_ms`` of a solve [ms].
        max_iterations: largest ``max_iterations`` of a solve.
        max_links: most ``<link>`` elements in a registered URDF.
        max_joints: most ``<joint>`` elements in a registered URDF.
        max_dof: most degrees of freedom a registered model keeps movable (after locking).
        max_depth: deepest kinematic tree of a registered URDF (links from the root).
        build_memory_mb: address-space cap of the child process that first builds a registered
            model [MiB].
        build_timeout_s: longest that child may take [s].
        max_restarts: largest ``max_restarts`` of a solve.
        max_work_ms: most solver time one request may ask for: targets x ``timeout_ms`` [ms]
            (checked before anything is queued; a larger request gets TOO_LARGE).
        max_queued_targets: most targets of requests waiting for a worker (a batch counts its
            targets, a single solve one) before new requests get BUSY.
        deadline_margin_ms: a request's deadline, unless it gives ``deadline_ms``, is its arrival
            plus targets x ``timeout_ms`` plus this margin [ms]; work that cannot start before
            its deadline is answered TIMED_OUT without being started.
        max_deadline_ms: a request's ``deadline_ms`` is cut to this [ms].
        chunk_ms: a worker stops starting the targets of a batch chunk after this long [ms] and
            hands the rest back to the queue; targets whose ``timeout_ms`` is longer make *long*
            jobs, of which one client holds at most ``workers - 1`` workers at a time.
        watchdog_margin_ms: a worker that has not answered a job within its budget plus this
            margin [ms] is killed and replaced, and the job answered FAILURE.
        measured_tolerance: how far outside a joint limit a given joint value (a seed, an FK
            input, a session's initial or measured state) may lie and be accepted, clamped onto
            the limit [rad] or [m]; farther is INVALID_ROBOT_STATE. 0 accepts none outside.
    """

    queue_size: int = 256
    max_payload_bytes: int = 16_000_000
    max_batch: int = 10_000
    max_urdf_bytes: int = 2_000_000
    max_models: int = 64
    max_timeout_ms: float = 10_000.0
    max_iterations: int = 10_000
    max_links: int = 1000
    max_joints: int = 1000
    max_dof: int = 64
    max_depth: int = 256
    build_memory_mb: int = 2048
    build_timeout_s: float = 30.0
    max_restarts: int = 1_000_000
    max_work_ms: float = 60_000.0
    max_queued_targets: int = 50_000
    deadline_margin_ms: float = 1_000.0
    max_deadline_ms: float = 600_000.0
    chunk_ms: float = 20.0
    watchdog_margin_ms: float = 2_000.0
    measured_tolerance: float = 1e-4

    def urdf(self) -> UrdfLimits:
        """The bounds a registered URDF is checked against before it is built."""
        return UrdfLimits(
            max_bytes=self.max_urdf_bytes,
            max_links=self.max_links,
            max_joints=self.max_joints,
            max_dof=self.max_dof,
            max_depth=self.max_depth,
        )


@dataclass
class SessionsConfig:
    """Streaming sessions of this instance (the TOML ``[sessions]`` table).

    Attributes:
        max_sessions: most sessions open at once (SESSION_LIMIT past it).
        threads: tick threads; sessions are spread over them.
        realtime_priority: ``SCHED_FIFO`` priority of the tick threads, 1-99; 0 keeps the normal
            policy. Where the OS refuses (no root or ``CAP_SYS_NICE``) the threads log a warning
            and run normally; they sleep until each deadline either way, so this only makes
            their wake-ups punctual on a busy machine.
        switch_interval: ``sys.setswitchinterval`` of the service process [s] (set at start):
            shorter makes tick wake-ups less late when other Python threads compute.
    """

    max_sessions: int = 64
    threads: int = 1
    realtime_priority: int = 10
    switch_interval: float = 0.001

    def validate(self) -> None:
        """Check the values (InvalidOptions naming the bad one and the valid range)."""
        checks = {
            "max_sessions": (isinstance(self.max_sessions, int), 1, 10_000),
            "threads": (isinstance(self.threads, int), 1, 64),
            "realtime_priority": (isinstance(self.realtime_priority, int), 0, 99),
            "switch_interval": (isinstance(self.switch_interval, int | float), 1e-5, 0.1),
        }
        for name, (typed, lo, hi) in checks.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not typed or not lo <= value <= hi:
                raise InvalidOptions(f"sessions.{name} must be in [{lo:g}, {hi:g}], got {value!r}")


@dataclass(frozen=True)
class ModelFile:
    """A robot model from a file, registered at start (a ``[[models]]`` table or ``--urdf``).

    It is registered as a register request with the same fields would be (the structure checks,
    the capped child build, the in-process build, the record in the data directory); a stored
    model of the same id with other content is replaced.

    Attributes:
        id: the model id (``[a-z0-9_-]{1,64}``; default: the file name without its suffixes).
        urdf: the URDF or xacro file (``.xacro``: expanded with the ``xacro`` package).
        tips: tip frames, the default first (``tip = "..."`` or ``tips = [...]``).
        lock: joints locked at neutral, on a chain or not.
        unlock: joints off the tips' root-to-tip chains kept movable.
        package_dirs: folders where ``package://PKG`` mesh names and xacro's ``$(find PKG)``
            resolve (one holding ``PKG``, or ``PKG`` itself).
        srdf: an SRDF file: its ``passive_joint`` entries are locked, and without ``tip`` the
            ``tip_link`` of its first ``<chain>`` group is the tip.
        description: one line for listings.
    """

    id: str
    urdf: str
    tips: tuple[str, ...]
    lock: tuple[str, ...] = ()
    unlock: tuple[str, ...] = ()
    package_dirs: tuple[str, ...] = ()
    srdf: str | None = None
    description: str = ""

    @classmethod
    def parse(cls, table: dict[str, Any], base: Path, where: str) -> ModelFile:
        """One ``[[models]]`` table; relative paths are taken from ``base`` (the TOML's folder).

        Raises:
            InvalidOptions: an unknown key, a missing ``urdf``, or no tip at all.
        """
        valid = {"id", "urdf", "tip", "tips", "lock", "unlock", "package_dirs", "srdf",
                 "description"}  # fmt: skip
        unknown = set(table) - valid
        if unknown:
            raise InvalidOptions(
                f"unknown keys {sorted(unknown)} in {where}; valid: {sorted(valid)}"
            )
        if not isinstance(table.get("urdf"), str) or not table["urdf"]:
            raise InvalidOptions(f'{where} needs urdf = "FILE" (a URDF or xacro file)')

        def path(value: str) -> str:
            p = Path(value).expanduser()
            return str(p if p.is_absolute() else base / p)

        def names(key: str) -> tuple[str, ...]:
            value = table.get(key, [])
            if isinstance(value, str):
                value = [value]
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise InvalidOptions(f"{where}: {key} must be a list of names, got {value!r}")
            return tuple(value)

        tips = names("tip") + tuple(t for t in names("tips") if t not in names("tip"))
        srdf = table.get("srdf")
        urdf = path(table["urdf"])
        model = cls(
            id=str(table.get("id") or model_id_of(urdf)),
            urdf=urdf,
            tips=tips,
            lock=names("lock"),
            unlock=names("unlock"),
            package_dirs=tuple(path(d) for d in names("package_dirs")),
            srdf=path(srdf) if isinstance(srdf, str) and srdf else None,
            description=str(table.get("description", "")),
        )
        if not model.tips and model.srdf is None:
            raise InvalidOptions(f'{where} ({urdf}) needs tip = "LINK" (or tips, or an srdf)')
        return model


def default_data_dir() -> str:
    """The per-user data directory: ``$XDG_STATE_HOME/ik-service``, else ``~/.local/state/...``.

    ``XDG_STATE_HOME`` counts only when it is an absolute path (as the XDG base directory
    specification says).
    """
    state = os.environ.get("XDG_STATE_HOME", "")
    base = Path(state) if os.path.isabs(state) else Path.home() / ".local" / "state"
    return str(base / "ik-service")


@dataclass
class ServiceConfig:
    """Everything the service needs besides the zenoh settings.

    Attributes:
        models: preset models to load (None: every preset).
        workers: solver worker processes.
        log_level: ``debug``, ``info``, ``warning`` or ``error``.
        fast_path: solve single targets first in the service process with a bounded pass (the
            seed and the seed-database neighbours, no random restarts; see
            :mod:`ik_service.wire.service`); False sends every solve to the workers.
        data_dir: where registered models are stored (``ik_service.wire.store``); None keeps
            them in memory only (lost on restart). Default: :func:`default_data_dir`.
        limits: see :class:`Limits`.
        sessions: see :class:`SessionsConfig`.
        model_files: models registered from files at start (``[[models]]``, ``--urdf``).
        zenoh: zenoh settings from the TOML ``[zenoh]`` table (``mode``, ``connect``, ``listen``,
            ``config``, ``multicast_scouting``, ``cfg``); flags override them.
        ros2: the TOML ``[ros2]`` table as read (checked by ``ik_service.ros2.config`` only when
            the adapter is enabled: ``--ros2`` or ``enabled = true`` in it), or None.
    """

    models: list[str] | None = None
    workers: int = field(default_factory=lambda: max(1, os.cpu_count() or 1))
    log_level: str = "info"
    fast_path: bool = True
    data_dir: str | None = field(default_factory=default_data_dir)
    limits: Limits = field(default_factory=Limits)
    sessions: SessionsConfig = field(default_factory=SessionsConfig)
    zenoh: dict[str, Any] = field(default_factory=dict)
    model_files: list[ModelFile] = field(default_factory=list)
    ros2: dict[str, Any] | None = None

    def validate(self) -> ServiceConfig:
        """Check the values.

        Raises:
            InvalidOptions: naming the bad value and the valid range.
        """
        if not (isinstance(self.workers, int) and 1 <= self.workers <= 64):
            raise InvalidOptions(f"workers must be an integer in [1, 64], got {self.workers!r}")
        if self.log_level not in ("debug", "info", "warning", "error"):
            raise InvalidOptions(
                f"log_level must be one of debug, info, warning, error; got {self.log_level!r}"
            )
        if not isinstance(self.fast_path, bool):
            raise InvalidOptions(f"fast_path must be true or false, got {self.fast_path!r}")
        if self.data_dir is not None and not isinstance(self.data_dir, str | os.PathLike):
            raise InvalidOptions(f"data_dir must be a path, got {self.data_dir!r}")
        tol = self.limits.measured_tolerance
        if isinstance(tol, bool) or not isinstance(tol, int | float) or not 0 <= tol <= 0.1:
            raise InvalidOptions(f"limits.measured_tolerance must be in [0, 0.1], got {tol!r}")
        for f in fields(Limits):
            value = getattr(self.limits, f.name)
            if f.name == "measured_tolerance":
                continue
            if not isinstance(value, int | float) or value <= 0:
                raise InvalidOptions(f"limits.{f.name} must be a positive number, got {value!r}")
        self.sessions.validate()
        ids = [m.id for m in self.model_files]
        if len(set(ids)) != len(ids):
            raise InvalidOptions(
                f"two models from files share an id: {sorted(ids)}; give each an id"
            )
        lim = self.limits
        if lim.max_queued_targets < lim.max_batch:
            raise InvalidOptions(
                f"limits.max_queued_targets ({lim.max_queued_targets}) must be at least "
                f"limits.max_batch ({lim.max_batch}): a largest batch must fit in the queue"
            )
        if lim.max_deadline_ms < lim.max_timeout_ms:
            raise InvalidOptions(
                f"limits.max_deadline_ms ({lim.max_deadline_ms:g}) must be at least "
                f"limits.max_timeout_ms ({lim.max_timeout_ms:g})"
            )
        return self


def load_toml(path: str | Path) -> ServiceConfig:
    """Read a service configuration file.

    The file has a ``[service]`` table (``models``, ``workers``, ``log_level``, ``fast_path``,
    ``data_dir``: a path, ``~`` expanded, or ``""`` for no data directory), a ``[limits]`` table
    (the fields of :class:`Limits`), a ``[sessions]`` table (the fields of
    :class:`SessionsConfig`), a ``[zenoh]`` table and ``[[models]]`` tables (:class:`ModelFile`).

    Raises:
        InvalidOptions: on an unreadable file or an unknown key.
    """
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise InvalidOptions(f"cannot read config file {path}: {exc}") from exc
    known = {"service", "limits", "sessions", "zenoh", "ros2", "models"}
    unknown = set(data) - known
    if unknown:
        raise InvalidOptions(f"unknown tables {sorted(unknown)} in {path}; valid: {sorted(known)}")
    svc = dict(data.get("service", {}))
    valid = {"models", "workers", "log_level", "fast_path", "data_dir"}
    if set(svc) - valid:
        raise InvalidOptions(
            f"unknown [service] keys {sorted(set(svc) - valid)}; valid: {sorted(valid)}"
        )
    lim = dict(data.get("limits", {}))
    lim_valid = {f.name for f in fields(Limits)}
    if set(lim) - lim_valid:
        raise InvalidOptions(
            f"unknown [limits] keys {sorted(set(lim) - lim_valid)}; valid: {sorted(lim_valid)}"
        )
    sess = dict(data.get("sessions", {}))
    sess_valid = {f.name for f in fields(SessionsConfig)}
    if set(sess) - sess_valid:
        raise InvalidOptions(
            f"unknown [sessions] keys {sorted(set(sess) - sess_valid)}; valid: {sorted(sess_valid)}"
        )
    tables = data.get("models", [])
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise InvalidOptions(f"models in {path} must be [[models]] tables (one per model)")
    base = Path(path).resolve().parent
    files = [
        ModelFile.parse(t, base, f"[[models]] #{i + 1} of {path}") for i, t in enumerate(tables)
    ]
    cfg = ServiceConfig(
        limits=Limits(**lim),
        sessions=SessionsConfig(**sess),
        zenoh=dict(data.get("zenoh", {})),
        model_files=files,
    )
    if "ros2" in data:
        cfg.ros2 = dict(data["ros2"])
    for key, value in svc.items():
        setattr(cfg, key, value)
    if isinstance(cfg.data_dir, str):
        cfg.data_dir = str(Path(cfg.data_dir).expanduser()) if cfg.data_dir else None
    return cfg.validate()


__all__ = [
    "Limits",
    "ModelFile",
    "ServiceConfig",
    "SessionsConfig",
    "default_data_dir",
    "load_toml",
]
