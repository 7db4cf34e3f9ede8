"""What every ``ik`` subcommand shares: exit codes, the parser class, argument types, output.

Each subcommand lives in a module of its own (``cli.py`` holds the small ones) and is added to
the parser by a function taking the subparsers object; the parser class given to
``add_subparsers`` (:class:`Parser`) shows every default in the help and, with ``--json``,
reports usage errors as JSON on stdout too.

Exit codes (:func:`exit_code`), the same for every subcommand:

| code | meaning |
|---|---|
| 0 | success |
| 1 | not solved: ``NO_IK_SOLUTION`` or ``TIMED_OUT`` (the best approximation is printed) |
| 2 | usage or bad request: bad flags or files, a zenoh configuration zenoh refuses, a request the service refused (unknown model, bad target, seed out of limits, ...) |
| 3 | no service or transport: nothing answers, no answer in time, cannot connect, ``BUSY``, ``FAILURE`` |
| 4 | access denied (a query the router's access control list most likely refused) |
| 130 | interrupted (Ctrl-C) |
"""  # noqa: E501

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any, NoReturn

from ik_contract.zconfig import add_zenoh_arguments

from ik_client.errors import (
    AccessDeniedError,
    BusyError,
    ConfigError,
    ConnectError,
    FailureError,
    NoServiceError,
    NotSolvedError,
    ProtocolError,
    ServiceError,
    ServiceTimeoutError,
    TransportError,
)

OK = 0
NOT_SOLVED = 1
USAGE = 2
NO_SERVICE = 3
DENIED = 4
INTERRUPTED = 130

EXIT_CODES_HELP = """\
exit codes:
  0    success
  1    not solved (NO_IK_SOLUTION or TIMED_OUT; the best approximation is printed)
  2    usage or bad request (bad flags or files, an unusable zenoh configuration, a request
       the service refused: unknown model, bad target, seed out of limits, ...)
  3    no service or transport (nothing answers, no answer in time, cannot connect, BUSY,
       FAILURE)
  4    access denied (most likely the zenoh router's access control list; see SECURITY.md)
  130  interrupted (Ctrl-C)

With --json every command prints JSON on stdout, errors included:
  {"error_code": ..., "error_name": ..., "message": ..., "exit_code": ...}
"""

QUAT_HELP = "unit quaternion in the order x y z w (the identity is 0 0 0 1)"
"""How every help text that takes a quaternion states its order."""


class UsageError(ValueError):
    """A bad argument found after parsing (exit code 2)."""


class Formatter(argparse.RawDescriptionHelpFormatter):
    """Help with every option's default shown (``(default: X)``) and descriptions as written.

    As ``argparse.ArgumentDefaultsHelpFormatter``, but an option without a default of its own
    (None, False, an empty list: the service's or the model's default applies, which its help
    text names) shows none.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if (
            "%(default)" in text
            or not action.option_strings
            or default is None
            or default is False
            or default == []
            or default is argparse.SUPPRESS
            or isinstance(action, argparse._VersionAction | argparse._HelpAction)
        ):
            return action.help
        return f"{text} (default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` with :class:`Formatter` and JSON usage errors.

    ``json_errors`` (set by the ``ik`` entry point when ``--json`` is on the command line) makes
    :meth:`error` print the error as JSON on stdout as well as the usage on stderr.
    """

    json_errors = False

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", Formatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        """Print the usage and ``message`` (and the JSON error with ``--json``), exit 2."""
        if Parser.json_errors:
            print_json(
                {"error_code": None, "error_name": "USAGE", "message": message, "exit_code": USAGE}
            )
        self.print_usage(sys.stderr)
        self.exit(USAGE, f"{self.prog}: error: {message}\n")


def common(sp: argparse.ArgumentParser) -> None:
    """``--json`` and the zenoh flags (after the subcommand too) on a subcommand's parser."""
    sp.add_argument("--json", action="store_true", help="print JSON instead of tables")
    add_zenoh_arguments(sp, repeat=True)


# -- argument types ------------------------------------------------------------------------------


def finite_float(text: str) -> float:
    """A finite number (NaN and infinities refused)."""
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return x


def _at_least(value: float, text: str, low: float, strict: bool, what: str) -> Any:
    """``value`` when it is above ``low`` (or at it, unless ``strict``); else a usage error."""
    if value < low or (strict and value == low):
        raise argparse.ArgumentTypeError(f"{text!r} must be {what}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0."""
    return float(_at_least(finite_float(text), text, 0.0, True, "> 0"))


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    return float(_at_least(finite_float(text), text, 0.0, False, ">= 0"))


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def positive_int(text: str) -> int:
    """An integer >= 1."""
    return int(_at_least(_integer(text), text, 1, False, "an integer >= 1"))


def non_negative_int(text: str) -> int:
    """An integer >= 0."""
    return int(_at_least(_integer(text), text, 0, False, "an integer >= 0"))


def joint_value(text: str) -> tuple[str, float]:
    """``NAME=VALUE`` (a joint name and a finite value [rad] or [m])."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"{text!r}: give NAME=VALUE, e.g. panda_joint4=-2.0")
    return name, finite_float(value)


# -- outcomes ------------------------------------------------------------------------------------

_KINDS: tuple[tuple[type[Exception], str], ...] = (
    (AccessDeniedError, "ACCESS_DENIED"),
    (NoServiceError, "NO_SERVICE"),
    (ServiceTimeoutError, "SERVICE_TIMEOUT"),
    (ConnectError, "CONNECT_FAILED"),
    (ProtocolError, "PROTOCOL_ERROR"),
    (TransportError, "TRANSPORT_ERROR"),
    (ConfigError, "BAD_CONFIG"),
)
"""``error_name`` of the client-side errors in the JSON output (wire errors keep their own)."""


def exit_code(exc: BaseException) -> int:
    """The ``ik`` exit code of an error (see the module docstring)."""
    if isinstance(exc, KeyboardInterrupt):
        return INTERRUPTED
    if isinstance(exc, AccessDeniedError):
        return DENIED
    if isinstance(exc, TransportError | BusyError | FailureError):
        return NO_SERVICE
    if isinstance(exc, NotSolvedError):
        return NOT_SOLVED
    return USAGE


def error_json(exc: BaseException) -> dict[str, Any]:
    """An error as the JSON object ``--json`` prints: wire code and name, message, exit code."""
    if isinstance(exc, ServiceError):
        return {
            "error_code": exc.code,
            "error_name": exc.name,
            "message": exc.message,
            "exit_code": exit_code(exc),
        }
    name = next((n for cls, n in _KINDS if isinstance(exc, cls)), "USAGE")
    code = exit_code(exc)
    return {"error_code": None, "error_name": name, "message": str(exc), "exit_code": code}


def print_json(obj: Any, *, indent: int | None = 2) -> None:
    """``obj`` as JSON on stdout (non-finite numbers as null, so the output is valid JSON)."""
    print(json.dumps(_finite(obj), indent=indent), flush=True)


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def table(rows: list[list[str]], header: list[str]) -> str:
    """A plain-text table with a header line."""
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    line = "  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))
    out = [line, "  ".join("-" * w for w in widths)]
    out += ["  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(out)


def progress(total: int, enabled: bool = True) -> Any:
    """A tqdm progress bar on stderr, shown only when stderr is a terminal (and ``enabled``)."""
    from tqdm import tqdm

    return tqdm(total=total, file=sys.stderr, disable=not (enabled and sys.stderr.isatty()))


__all__ = [
    "DENIED",
    "EXIT_CODES_HELP",
    "INTERRUPTED",
    "NOT_SOLVED",
    "NO_SERVICE",
    "OK",
    "QUAT_HELP",
    "USAGE",
    "Formatter",
    "Parser",
    "UsageError",
    "common",
    "error_json",
    "exit_code",
    "finite_float",
    "joint_value",
    "non_negative_float",
    "non_negative_int",
    "positive_float",
    "positive_int",
    "print_json",
    "progress",
    "table",
]
