"""What is stored about a registered model: the registration, its record, which record wins.

A record is a JSON object::

    {"format": 1, "model": id, "state": "registered" | "unregistered", "stamp_ns": int,
     "sha256": hex | null, "registration": {urdf, tip, tips, lock, [unlock,] description} | null,
     "checked": {"build_memory_mb": int, "build_timeout_s": float} | null}

``sha256`` is the SHA-256 of the canonical registration (:meth:`Registration.canonical`: the
five fields, and ``unlock`` when it is not empty, as compact JSON with sorted keys, ASCII only,
``lock`` and ``unlock`` sorted; a registration without ``unlock`` hashes as before it existed).
``stamp_ns`` is the wall-clock time [ns] at which the accepting instance registered or
unregistered the model; between two records of one id the newer wins (:func:`newest`). An
``unregistered`` record (no registration) keeps an instance that restarts with an old copy from
bringing the model back.
``checked`` names the caps of the capped child build (``ik_service.wire.builder``) the
registration passed on this instance; it is never sent to other instances.

The same records travel between instances (:mod:`ik_service.wire.definitions`) and live on disk
(:mod:`ik_service.wire.store`).
"""

from __future__ import annotations

import functools
import hashlib
import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

FORMAT = 1
"""Version of the record format."""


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
        unlock: joints off the tips' chains kept movable, sorted.
    """

    urdf: str
    tip: str
    tips: tuple[str, ...] = ()
    lock: tuple[str, ...] = ()
    description: str = ""
    unlock: tuple[str, ...] = ()

    @classmethod
    def of(cls, request: Mapping[str, Any]) -> Registration:
        """The registration of a (schema-checked) register request or stored registration."""
        return cls(
            urdf=str(request["urdf"]),
            tip=str(request["tip"]),
            tips=tuple(str(t) for t in request.get("tips") or ()),
            lock=tuple(sorted(str(j) for j in request.get("lock") or ())),
            description=str(request.get("description") or ""),
            unlock=tuple(sorted(str(j) for j in request.get("unlock") or ())),
        )

    def request(self) -> dict[str, Any]:
        """The register request fields (without ``v``; ``unlock`` only when not empty)."""
        fields: dict[str, Any] = {
            "urdf": self.urdf,
            "tip": self.tip,
            "tips": list(self.tips),
            "lock": list(self.lock),
            "description": self.description,
        }
        if self.unlock:
            fields["unlock"] = list(self.unlock)
        return fields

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
    for name in ("tips", "lock", "unlock"):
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
        if held is None or rank(r) > rank(held):
            out[r.model] = r
    return out


def rank(r: Record) -> tuple[int, bool, str]:
    """The order of :func:`newest`: stamp, then registered over unregistered, then hash."""
    return (r.stamp_ns, r.registered, r.sha256 or "")


__all__ = ["FORMAT", "BadRecord", "BuildCaps", "Record", "Registration", "newest", "rank"]
