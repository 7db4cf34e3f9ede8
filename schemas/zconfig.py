"""One helper builds the zenoh ``Config`` from the flags zenoh's own tools take.

Used by the service (``ik-service``), the client library, the ``ik`` command line and the router
helper, so the same flags mean the same thing everywhere:

``--config FILE`` (json5), ``--mode {peer,client,router}``, ``--connect ENDPOINT`` (repeatable),
``--listen ENDPOINT`` (repeatable), ``--no-multicast-scouting`` (the default here; the opposite is
``--multicast-scouting``), ``--cfg KEY:VALUE`` (json5 value at a config path, repeatable).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where the service listens and clients connect by default."""


@dataclass
class ZenohOptions:
    """Zenoh settings, as given by flags (None / empty: keep the config file's or zenoh's value).

    Attributes:
        config: path of a json5 zenoh configuration file.
        mode: ``peer``, ``client`` or ``router``.
        connect: endpoints to connect to, e.g. ``tcp/127.0.0.1:7447``.
        listen: endpoints to listen on.
        multicast_scouting: enable multicast scouting (off by default).
        cfg: ``KEY:VALUE`` pairs; VALUE is json5 inserted at config path KEY.
    """

    config: str | None = None
    mode: str | None = None
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    multicast_scouting: bool = False
    cfg: list[str] = field(default_factory=list)

    def to_config(self) -> zenoh.Config:
        """Build the zenoh ``Config`` (see :func:`zenoh_config`)."""
        return zenoh_config(self)


def add_zenoh_arguments(
    parser: argparse.ArgumentParser,
    *,
    repeat: bool = False,
    mode_default: str | None = None,
    connect_default: Sequence[str] = (),
    listen_default: Sequence[str] = (),
) -> None:
    """Add the zenoh flags to a parser (defaults are applied by :func:`options_from_args`).

    Args:
        parser: the parser (or subparser) to extend.
        repeat: the flags are already on a parent parser; add them here without defaults, so
            they may also be given after a subcommand (``ik solve ... --connect EP``).
        mode_default, connect_default, listen_default: the defaults the command gives
            :func:`options_from_args`, named in the help (without a config file).
    """
    if repeat:
        d: dict[str, Any] = {"default": argparse.SUPPRESS}
        lists: dict[str, Any] = d
    else:
        d, lists = {}, {"default": []}

    def shown(text: str, default: Sequence[str] | str | None) -> str:
        if not default or repeat:
            return text
        value = default if isinstance(default, str) else " ".join(default)
        return f"{text} (default without --config: {value})"

    g = parser.add_argument_group("zenoh")
    g.add_argument("--config", "-c", metavar="FILE", help="zenoh configuration file (json5)", **d)
    g.add_argument(
        "--mode",
        "-m",
        choices=("peer", "client", "router"),
        help=shown("zenoh session mode", mode_default),
        **d,
    )
    g.add_argument(
        "--connect",
        "-e",
        action="append",
        metavar="ENDPOINT",
        help=shown("endpoint to connect to, <protocol>/<address> (repeatable)", connect_default),
        **lists,
    )
    g.add_argument(
        "--listen",
        "-l",
        action="append",
        metavar="ENDPOINT",
        help=shown("endpoint to listen on (repeatable)", listen_default),
        **lists,
    )
    g.add_argument(
        "--no-multicast-scouting",
        dest="multicast_scouting",
        action="store_false",
        help="disable multicast scouting (the default)",
        **(d if repeat else {"default": None}),
    )
    g.add_argument(
        "--multicast-scouting",
        dest="multicast_scouting",
        action="store_true",
        help="enable multicast scouting",
        **(d if repeat else {"default": None}),
    )
    g.add_argument(
        "--cfg",
        action="append",
        metavar="KEY:VALUE",
        help="set a zenoh config value (json5), e.g. --cfg 'transport/shared_memory/enabled:false'",
        **lists,
    )


def options_from_args(
    args: argparse.Namespace,
    *,
    default_mode: str,
    default_connect: Sequence[str] = (),
    default_listen: Sequence[str] = (),
    base: dict[str, Any] | None = None,
) -> ZenohOptions:
    """Zenoh options from parsed flags; defaults apply only when neither flags nor ``--config`` say.

    Args:
        args: parsed flags (see :func:`add_zenoh_arguments`).
        default_mode: mode when no flag and no config file give one.
        default_connect: connect endpoints when none are given and there is no config file.
        default_listen: listen endpoints when none are given and there is no config file.
        base: settings from another source (the service's TOML ``[zenoh]`` table), below flags.
    """
    base = dict(base or {})
    config = args.config or base.get("config")
    has_file = config is not None
    mode = args.mode or base.get("mode") or (None if has_file else default_mode)
    connect = (
        list(args.connect)
        or list(base.get("connect", ()))
        or ([] if has_file else list(default_connect))
    )
    listen = (
        list(args.listen)
        or list(base.get("listen", ()))
        or ([] if has_file else list(default_listen))
    )
    scouting = args.multicast_scouting
    if scouting is None:
        scouting = bool(base.get("multicast_scouting", False))
    cfg = list(base.get("cfg", ())) + list(args.cfg)
    return ZenohOptions(config, mode, connect, listen, scouting, cfg)


def zenoh_config(opts: ZenohOptions) -> zenoh.Config:
    """Build a zenoh ``Config``: file first, then mode, endpoints, scouting, then ``--cfg`` pairs.

    Raises:
        ValueError: on a config file zenoh cannot read, a ``--cfg`` value without ``:`` or a
            value zenoh rejects.
    """
    try:
        conf = zenoh.Config.from_file(opts.config) if opts.config else zenoh.Config()
    except Exception as exc:  # zenoh raises ZError
        detail = str(exc).split(" at /", 1)[0]  # without zenoh's source location
        raise ValueError(f"zenoh config file {opts.config}: {detail}") from exc
    for flag, endpoints in (("connect endpoint", opts.connect), ("listen endpoint", opts.listen)):
        for endpoint in endpoints:
            check_endpoint(endpoint, flag)
    try:
        if opts.mode:
            conf.insert_json5("mode", json.dumps(opts.mode))
        if opts.connect:
            conf.insert_json5("connect/endpoints", json.dumps(opts.connect))
        if opts.listen or not opts.config:
            # Without a file, an empty list stops zenoh's default of listening on every interface.
            conf.insert_json5("listen/endpoints", json.dumps(opts.listen))
    except Exception as exc:  # zenoh raises ZError
        raise ValueError(f"zenoh refused the configuration: {zenoh_detail(exc)}") from exc
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(opts.multicast_scouting)))
    for pair in opts.cfg:
        key, sep, value = pair.partition(":")
        if not sep or not key:
            raise ValueError(f"--cfg takes KEY:VALUE (json5 value), got {pair!r}")
        try:
            conf.insert_json5(key, value)
        except Exception as exc:  # zenoh raises ZError
            raise ValueError(f"--cfg {pair!r}: {zenoh_detail(exc)}") from exc
    return conf


_ENDPOINT = re.compile(r"[a-z][a-z0-9+.-]*/\S+")


def check_endpoint(endpoint: str, flag: str = "endpoint") -> str:
    """``endpoint`` when it has zenoh's form ``<protocol>/<address>``, else a clear ValueError.

    Raises:
        ValueError: naming the endpoint, the expected form and, for ``HOST:PORT``, the ``tcp/``
            endpoint meant.
    """
    if _ENDPOINT.fullmatch(endpoint):
        return endpoint
    hint = f" (did you mean tcp/{endpoint}?)" if re.fullmatch(r"[^/\s]+:\d+", endpoint) else ""
    raise ValueError(
        f"{flag} {endpoint!r}: a zenoh endpoint is <protocol>/<address>, e.g. {DEFAULT_ENDPOINT}"
        f"{hint}"
    )


def zenoh_detail(exc: Exception | str) -> str:
    """A zenoh error's message on one line, without zenoh's source locations."""
    text = re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(exc).strip())
    match = re.search(r'msg: "(.*?)"', text)  # a Json5Err wraps the message
    return " ".join((match.group(1) if match else text).split())


def _endpoints(conf: zenoh.Config) -> list[str]:
    """The connect endpoints of a zenoh config (a list, or lists per mode)."""
    try:
        value = json.loads(conf.get_json("connect/endpoints"))
    except Exception:
        return []
    if isinstance(value, dict):
        return [str(e) for v in value.values() for e in (v or [])]
    return [str(e) for e in value or []]


def _tcp_reachable(endpoint: str, timeout: float = 0.5) -> bool | None:
    """Whether a TCP connection to a ``tcp/``, ``tls/`` or ``ws/`` endpoint succeeds (else None)."""
    proto, _, rest = endpoint.partition("/")
    if proto not in ("tcp", "tls", "ws"):
        return None
    host, sep, port = rest.split("#", 1)[0].split("?", 1)[0].rpartition(":")
    if not sep or not port.isdigit():
        return None
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            return True
    except OSError:
        return False


TLS_FILES = (
    "root_ca_certificate",
    "connect_certificate",
    "connect_private_key",
    "listen_certificate",
    "listen_private_key",
)
"""The ``transport/link/tls`` settings that name files."""


def _unreadable_tls_files(conf: zenoh.Config) -> list[str]:
    """``setting: path`` for each TLS file the config names that cannot be read."""
    out = []
    for name in TLS_FILES:
        try:
            path = json.loads(conf.get_json(f"transport/link/tls/{name}"))
        except Exception:
            continue
        if isinstance(path, str) and path and not os.access(path, os.R_OK):
            out.append(f"transport/link/tls/{name}: {path}")
    return out


def connect_problem(conf: zenoh.Config, exc: Exception | str) -> str:
    """Why ``zenoh.open(conf)`` failed, in one line a user can act on.

    Checks the TLS files the config names, then probes the connect endpoints over TCP: nothing
    listening, or something listening that refused the zenoh link (credentials, or ``tcp/``
    against a ``tls/`` listener).
    """
    detail = zenoh_detail(exc)
    missing = _unreadable_tls_files(conf)
    if missing:
        return f"could not open a zenoh session: cannot read {'; '.join(missing)} (zenoh: {detail})"
    endpoints = _endpoints(conf)
    where = ", ".join(endpoints) or "the configured endpoints"
    probes = [_tcp_reachable(e) for e in endpoints]
    if any(p is True for p in probes):
        return (
            f"could not open a zenoh session: {where} accepts TCP connections but refused the "
            "zenoh link. With TLS client certificates or user/password (SECURITY.md) the router "
            "did not accept this client's credentials: no certificate, one from another CA or "
            "expired, a router name the certificate does not match, a wrong password; or tcp/ "
            f"was used against a tls/ listener (zenoh: {detail})"
        )
    if probes and all(p is False for p in probes):
        return (
            f"could not open a zenoh session: nothing accepts connections at {where}; start the"
            f" router or ik-service there, or check --connect (zenoh: {detail})"
        )
    return f"could not open a zenoh session with {where}: {detail}"


def viewer_problem(url: str, timeout: float = 1.0) -> str | None:
    """Why no Rerun viewer can take a trace at ``url`` (nothing accepts TCP there), or None.

    A probe bounded by ``timeout`` [s], for the service's ``--rerun-connect`` and ``ik trace
    --viewer``: the Rerun SDK itself retries an unreachable viewer for many seconds, and waits
    for it once more when it shuts down.
    """
    rest = url.split("://", 1)[-1].split("/", 1)[0]
    host, sep, port = rest.rpartition(":")
    host, port = (host, port) if sep and port.isdigit() else (rest, "9876")
    if _tcp_reachable(f"tcp/{host or '127.0.0.1'}:{port}", timeout):
        return None
    return (
        f"no Rerun viewer at {url}: nothing accepts connections on {host}:{port}; start one "
        "first (`rerun` listens on 9876)"
    )


__all__ = [
    "DEFAULT_ENDPOINT",
    "ZenohOptions",
    "add_zenoh_arguments",
    "check_endpoint",
    "connect_problem",
    "options_from_args",
    "viewer_problem",
    "zenoh_config",
    "zenoh_detail",
]
