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
"error": <exception class name>, "message": ...}``.
"""

from __future__ import annotations

import signal
import subprocess
import sys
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
    if answer.get("ok"):
        return int(answer["dof"])
    cls = _RELAYED.get(str(answer.get("error")), errors.InvalidModel)
    raise cls.relayed(str(answer.get("message", "invalid model")))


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
    sys.stdout.buffer.write(msgpack.packb(_build(message), use_bin_type=True))
    sys.stdout.buffer.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
