"""A registered model is first built in a short-lived child process with capped memory.

The URDF's structure is checked before anything is built (``ik_service.models.urdf``), which keeps
every known hostile input away from Pinocchio. This is the second line: the first build of a
registered model runs in a child process (``python -m ik_service.wire.builder``) whose address
space is capped (``RLIMIT_AS``) and whose run time is bounded, so a URDF that would still crash
Pinocchio, exhaust memory or hang costs one child, never the service. Only when the child built
the model (and checked it, as the service will) does the service build it in-process.

Protocol: the parent writes one msgpack map ``{"id", "request", "limits"}`` (a checked register
request and the service's :class:`~ik_service.wire.config.Limits` fields) on the child's stdin;
the child answers one msgpack map on stdout: ``{"ok": true, "dof": n}`` or ``{"ok": false,
"error": <exception class name>, "message": ...}``. For several models at once
(:func:`probe_many`, used at start-up) the map is ``{"items": [{"id", "request"}, ...],
"limits"}`` and the child answers one map per item, in order, each as soon as it is built.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from typing import Any

import msgpack

from ik_service import errors
from ik_service.wire.config import Limits

_RELAYED: dict[str, type[errors.IKError]] = {
    cls.__name__: cls
    for cls in (
        errors.InvalidModel,
        errors.TooLarge,
        errors.JointNotFound,
        errors.FrameNotFound,
        errors.ModelExists,
        errors.InvalidOptions,
    )
}
"""Errors a child may report; any other failure becomes :class:`~ik_service.errors.InvalidModel`."""


def probe(model_id: str, request: dict[str, Any], limits: Limits) -> int:
    """Build the model of a register request in a child process; its degrees of freedom.

    Args:
        model_id: the new model's id.
        request: the checked register request (``urdf``, ``tip``, optional ``lock``, ``tips``).
        limits: the service's limits (URDF bounds, ``build_memory_mb``, ``build_timeout_s``).

    Raises:
        IKError: the error the child raised (InvalidModel, TooLarge, JointNotFound, ...), or
            InvalidModel when the child crashed, ran out of memory or time.
    """
    fields = {k: getattr(limits, k) for k in limits.__dataclass_fields__}
    payload = msgpack.packb(
        {"id": model_id, "request": request, "limits": fields}, use_bin_type=True
    )
    try:
        done = subprocess.run(
            [sys.executable, "-m", "ik_service.wire.builder"],
            input=payload,
            capture_output=True,
            timeout=limits.build_timeout_s,
            check=False,
        )
    except subprocess.TimeoutExpired:
        raise errors.InvalidModel(
            f"building the model took longer than {limits.build_timeout_s:g} s; "
            "simplify the URDF (fewer links and joints)"
        ) from None
    try:
        answer = msgpack.unpackb(done.stdout, raw=False) if done.stdout else None
    except Exception:
        answer = None
    if not isinstance(answer, dict):
        if done.returncode < 0:
            how = f"crashed ({signal.Signals(-done.returncode).name})"
        else:
            how = f"failed (exit {done.returncode})"
        raise errors.InvalidModel(
            f"building the model {how} in the builder process (capped at "
            f"{limits.build_memory_mb} MiB); the URDF is not usable as it is"
        )
    return _answer(answer)


def _answer(answer: Any) -> int:
    if not isinstance(answer, dict):
        raise errors.InvalidModel("the builder process answered nonsense")
    if answer.get("ok"):
        return int(answer["dof"])
    cls = _RELAYED.get(str(answer.get("error")), errors.InvalidModel)
    raise cls.relayed(str(answer.get("message", "invalid model")))


def probe_many(
    items: list[tuple[str, dict[str, Any]]], limits: Limits
) -> list[int | errors.IKError]:
    """:func:`probe` for several models in one child process (one interpreter start for all).

    Each model has ``limits.build_timeout_s`` from the previous answer. When the child crashes,
    runs out of memory or time, the model it was building and the ones after it are probed one by
    one with :func:`probe` (so a hostile model fails alone, with its own error).

    Returns:
        Per item, in order: its degrees of freedom, or the error :func:`probe` would raise.
    """
    if len(items) <= 1:
        return [_one(model_id, request, limits) for model_id, request in items]
    fields = {k: getattr(limits, k) for k in limits.__dataclass_fields__}
    payload = msgpack.packb(
        {"items": [{"id": m, "request": r} for m, r in items], "limits": fields},
        use_bin_type=True,
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "ik_service.wire.builder"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
    )
    out: list[int | errors.IKError] = []
    try:
        assert proc.stdin is not None and proc.stdout is not None
        try:
            proc.stdin.write(payload)
            proc.stdin.close()
        except OSError:
            pass  # the child died at once: every item is probed alone below
        unpacker = msgpack.Unpacker(raw=False)
        fd = proc.stdout.fileno()
        deadline = time.monotonic() + limits.build_timeout_s
        while len(out) < len(items):
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                break
            data = os.read(fd, 1 << 16)
            if not data:
                break
            unpacker.feed(data)
            for answer in unpacker:
                try:
                    out.append(_answer(answer))
                except errors.IKError as exc:
                    out.append(exc)
                deadline = time.monotonic() + limits.build_timeout_s
    finally:
        proc.kill()
        proc.wait()
    return out + [_one(m, r, limits) for m, r in items[len(out) :]]


def _one(model_id: str, request: dict[str, Any], limits: Limits) -> int | errors.IKError:
    try:
        return probe(model_id, request, limits)
    except errors.IKError as exc:
        return exc


def _build(message: dict[str, Any]) -> dict[str, Any]:
    from ik_service.models import Registry
    from ik_service.wire import handlers

    limits = Limits(**message["limits"])
    try:
        robot = handlers.register(Registry(), message["id"], message["request"], limits)
    except errors.IKError as exc:
        return {"ok": False, "error": type(exc).__name__, "message": exc.message}
    except MemoryError:
        return {
            "ok": False,
            "error": "InvalidModel",
            "message": f"building the model needs more than {limits.build_memory_mb} MiB",
        }
    except Exception as exc:  # Pinocchio's own failures, e.g. std::bad_alloc under the cap
        return {
            "ok": False,
            "error": "InvalidModel",
            "message": f"the model cannot be built: {type(exc).__name__}: {exc}",
        }
    return {"ok": True, "dof": robot.n}


def main() -> int:
    """Child entry point: cap the address space, build, answer on stdout."""
    import resource

    message = msgpack.unpackb(sys.stdin.buffer.read(), raw=False)
    cap = int(message["limits"]["build_memory_mb"]) << 20
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    for item in message.get("items", [message]):
        one = {"id": item["id"], "request": item["request"], "limits": message["limits"]}
        sys.stdout.buffer.write(msgpack.packb(_build(one), use_bin_type=True))
        sys.stdout.buffer.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
