"""``ik trace``: watch a session's references from another process and log them to Rerun.

Subscribes to ``<prefix>/<model>/sess/<sid>/ref`` (``<sid>`` may be ``*``: every session of the
model) over zenoh and logs, per reference: the position and rotation error, the reference joints
and velocities, the state (a text line at each change), the delivery latency (receive time minus
the reference's ``stamp_ns``, both wall clocks) and the gaps in ``seq`` (references this process
never received). Timelines: ``seq`` (the session's tick) and ``time`` (the reference's stamp).
The robot is drawn too, moved by the references (joints matched by name): from ``--urdf FILE``
(a URDF or xacro file; ``package://`` meshes from ``--package-dir``, the file's folders and
``ROS_PACKAGE_PATH``), else, for a preset, from the example-robot-data installed here (the
model's info names its file).

::

    ik trace panda '*' --save refs.rrd --duration 10       # or: python -m ik_client.trace_cli ...
    ik trace panda 3f2a... --viewer                          # to a running `rerun` viewer

The zenoh callback only appends the decoded message to a list; the main thread sends the
collected references as columns every 100 ms. Depends on zenoh, msgpack and rerun-sdk (never on
the service's code).

``<prefix>`` is :data:`ik_contract.keys.PREFIX`; :mod:`ik_contract.keys` builds every key.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh
from ik_contract import VERSION, keys
from ik_contract.zconfig import (
    DEFAULT_ENDPOINT,
    add_zenoh_arguments,
    options_from_args,
    viewer_problem,
)

DEFAULT_VIEWER = "rerun+http://127.0.0.1:9876/proxy"
FLUSH_S = 0.1
"""Period of the logging loop [s]."""


def add_trace_parser(subparsers: Any, *, zenoh_options: bool = True) -> argparse.ArgumentParser:
    """Register the ``trace`` subcommand on an ``argparse`` subparsers object.

    Args:
        subparsers: the result of ``parser.add_subparsers()``.
        zenoh_options: add the zenoh flags of :mod:`ik_contract.zconfig` (``--connect``,
            ``--mode``, ``--config``, ...); leave False when the parent parser already has them.

    Returns:
        The subcommand's parser (its ``func`` default is :func:`run_trace`).

    """
    p = subparsers.add_parser(
        "trace",
        help="log a session's references to Rerun",
        description=__doc__.split("\n", 1)[0] if __doc__ else None,
    )
    p.add_argument("model", help="model id, e.g. panda")
    p.add_argument("session", help="session id, or '*' for every session of the model")
    if zenoh_options:
        add_zenoh_arguments(p)
    sink = p.add_mutually_exclusive_group()
    sink.add_argument("--save", type=Path, metavar="FILE", help="write an .rrd file")
    sink.add_argument(
        "--viewer",
        nargs="?",
        const=DEFAULT_VIEWER,
        metavar="URL",
        help=f"stream to a running viewer (default {DEFAULT_VIEWER}; the default sink)",
    )
    p.add_argument(
        "--urdf",
        type=Path,
        metavar="FILE",
        help="draw this URDF or xacro file, moved by the refs (default: a preset's own file)",
    )
    p.add_argument(
        "--package-dir",
        action="append",
        default=[],
        metavar="DIR",
        help="where package://PKG mesh names of --urdf resolve (repeatable)",
    )
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--max-refs", type=int, default=None, help="stop after this many references")
    p.add_argument(
        "--until-closed",
        action="store_true",
        help="stop when a followed session reports the state 'closed' or goes silent for 2 s",
    )
    p.set_defaults(func=run_trace)
    return p


class _Collector:
    """Zenoh callback side: decode and append (no rerun, no I/O)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.pending: list[tuple[int, dict[str, Any]]] = []
        self.received = 0
        self.undecodable = 0
        self.last_ns = time.monotonic_ns()

    def __call__(self, sample: zenoh.Sample) -> None:
        now = time.time_ns()
        try:
            msg = msgpack.unpackb(sample.payload.to_bytes())
            if not isinstance(msg, dict) or "seq" not in msg or "position" not in msg:
                raise ValueError("not a ref message")
        except Exception:
            with self.lock:
                self.undecodable += 1
            return
        with self.lock:
            self.pending.append((now, msg))
            self.received += 1
            self.last_ns = time.monotonic_ns()

    def drain(self) -> list[tuple[int, dict[str, Any]]]:
        with self.lock:
            out, self.pending = self.pending, []
        return out


def package_path_for(urdf: Path) -> list[str]:
    """Folders to add to ``ROS_PACKAGE_PATH`` so the URDF's ``package://NAME/...`` meshes resolve.

    For each package name used in the file, the nearest ancestor of the file named NAME is
    taken as the package (its parent goes on the path), as in an installed ROS share folder or
    example-robot-data's ``share/example-robot-data/robots/...``.
    """
    try:
        text = urdf.read_text(errors="replace")
    except OSError:
        return []
    names = set(re.findall(r"package://([^/\"'\s]+)/", text))
    found: list[str] = []
    for name in sorted(names):
        for parent in urdf.resolve().parents:
            if parent.name == name:
                found.append(str(parent.parent))
                break
    return found


def resolved_urdf(path: Path, package_dirs: list[str]) -> Path:
    """A URDF file with absolute mesh names (a xacro expanded), written beside the temp files.

    Raises:
        ValueError: the file cannot be read or expanded (:mod:`ik_contract.robotfile`).
    """
    import tempfile

    from ik_contract.robotfile import read_description

    text = read_description(path, package_dirs=package_dirs, max_bytes=64_000_000)
    out = Path(tempfile.mkdtemp(prefix="ik-trace-")) / f"{path.name.split('.')[0]}.urdf"
    out.write_text(text, encoding="utf-8")
    return out


def preset_urdf(z: zenoh.Session, model: str) -> Path | None:
    """The URDF file of a preset model, from its info's ``source`` and example-robot-data here.

    None (no robot drawn, the plots only) when the model is not a preset, the service does not
    answer within 3 s, or example-robot-data is not installed.
    """
    from ik_contract.robotfile import shipped_file

    request = msgpack.packb({"v": VERSION})
    for reply in z.get(keys.svc(model, "info"), payload=request, timeout=3.0):
        if reply.ok is None:
            continue
        try:
            info = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
        except Exception:
            return None
        return shipped_file(str(info.get("source", ""))) if isinstance(info, dict) else None
    return None


def _num(x: Any) -> float:
    return float(x) if isinstance(x, int | float) and not isinstance(x, bool) else math.nan


class _SessionLog:
    """What is logged for one session id."""

    def __init__(self, rec: Any, sid: str, names: list[str], urdf: Path | None) -> None:
        import rerun as rr

        self.rr = rr
        self.rec = rec
        self.root = f"refs/{sid}"
        self.names = names
        self.last_seq: int | None = None
        self.last_state: str | None = None
        self.count = 0
        self.gaps = 0
        rec.log(f"{self.root}/joints/position", rr.SeriesLines(names=names), static=True)
        rec.log(f"{self.root}/joints/velocity", rr.SeriesLines(names=names), static=True)
        self.joints: list[tuple[int, Any]] = []
        self.robot_paths: list[str] = []
        if urdf is not None:
            # The loader takes the prefix as one entity-path part.
            tree = rr.urdf.UrdfTree.from_file_path(
                urdf, entity_path_prefix=f"urdf_{sid}", frame_prefix=f"{sid}/"
            )
            tree.log_urdf_to_recording(rec)
            self.robot_paths = [
                f"+ /urdf_{sid}/**",
                f"- /urdf_{sid}/{tree.name}/collision_geometries/**",
            ]
            for i, name in enumerate(names):
                joint = tree.get_joint_by_name(name)
                if joint is not None:
                    self.joints.append((i, joint))

    def log(self, batch: list[tuple[int, dict[str, Any]]]) -> None:
        rr, rec, root = self.rr, self.rec, self.root
        seq = np.array([int(m["seq"]) for _, m in batch], dtype=np.int64)
        stamp = np.array([int(m.get("stamp_ns", recv)) for recv, m in batch], dtype=np.int64)
        recv = np.array([r for r, _ in batch], dtype=np.int64)
        idx = [
            rr.TimeColumn("seq", sequence=seq),
            rr.TimeColumn("time", timestamp=stamp.astype("datetime64[ns]")),
        ]

        def scalars(entity: str, values: Any) -> None:
            rec.send_columns(
                f"{root}/{entity}", indexes=idx, columns=rr.Scalars.columns(scalars=values)
            )

        pos_mm = 1e3 * np.array([_num(m.get("pos_err")) for _, m in batch])
        scalars("error/position", pos_mm)  # [mm], as the service's own trace
        scalars("error/rotation", np.degrees([_num(m.get("rot_err")) for _, m in batch]))
        scalars("latency", (recv - stamp) / 1e9)
        n = len(self.names)
        q = np.array([(list(m["position"]) + [math.nan] * n)[:n] for _, m in batch], dtype=float)
        dq = np.array(
            [(list(m.get("velocity") or []) + [math.nan] * n)[:n] for _, m in batch], dtype=float
        )
        scalars("joints/position", q)
        scalars("joints/velocity", dq)
        for i, joint in self.joints:
            rec.send_columns(
                f"{root}/joint_tf/{joint.name}",
                indexes=idx,
                columns=joint.compute_transform_columns(q[:, i], clamp=False),
            )
        texts, rows = [], []
        for k, (_, m) in enumerate(batch):
            s = int(m["seq"])
            if self.last_seq is not None and s > self.last_seq + 1:
                self.gaps += s - self.last_seq - 1
            self.last_seq = s
            state = str(m.get("state"))
            if state != self.last_state:
                texts.append(f"seq {s}: {state}")
                rows.append(k)
                self.last_state = state
        if rows:
            sel = np.asarray(rows)
            rec.send_columns(
                f"{root}/state",
                indexes=[
                    rr.TimeColumn("seq", sequence=seq[sel]),
                    rr.TimeColumn("time", timestamp=stamp[sel].astype("datetime64[ns]")),
                ],
                columns=rr.TextLog.columns(text=texts, level=["INFO"] * len(texts)),
            )
        self.count += len(batch)


def _blueprint(sessions: dict[str, _SessionLog]) -> Any:
    import rerun.blueprint as rrb

    tabs = []
    for sid, log in sessions.items():
        root = f"/refs/{sid}"
        lower: list[Any] = [
            rrb.TimeSeriesView(name="reference joints", origin=f"{root}/joints/position"),
            rrb.TimeSeriesView(name="joint velocities", origin=f"{root}/joints/velocity"),
        ]
        if log.robot_paths:
            lower.append(
                rrb.Spatial3DView(
                    name="robot", origin="/", contents=[f"+ {root}/joint_tf/**", *log.robot_paths]
                )
            )
        tabs.append(
            rrb.Vertical(
                rrb.Horizontal(
                    rrb.TimeSeriesView(name="position error [mm]", origin=f"{root}/error/position"),
                    rrb.TimeSeriesView(
                        name="rotation error [deg]", origin=f"{root}/error/rotation"
                    ),
                    rrb.TimeSeriesView(name="delivery latency [s]", origin=f"{root}/latency"),
                ),
                rrb.Horizontal(*lower),
                rrb.TextLogView(name="state", origin=f"{root}/state"),
                row_shares=[3, 3, 1],
                name=f"refs {sid}",
            )
        )
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.TimePanel(timeline="seq"))


def run_trace(args: argparse.Namespace) -> int:
    """Run ``ik trace`` with parsed arguments; returns the exit code.

    Prints one JSON line at the end: ``{"refs", "sessions", "gaps", "undecodable", "file"}``.
    """
    import rerun as rr

    if args.session != "*" and not args.session.replace("-", "").replace("_", "").isalnum():
        print(
            f"error: session id {args.session!r} must match [a-z0-9_-]+ or be '*'", file=sys.stderr
        )
        return 2
    try:
        zconf = options_from_args(
            args, default_mode="peer", default_connect=[DEFAULT_ENDPOINT]
        ).to_config()
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    viewer = args.viewer or DEFAULT_VIEWER
    if args.save is None:
        problem = viewer_problem(viewer)
        if problem is not None:  # the SDK would retry for many seconds, then fail at exit
            print(f"ik trace: {problem}, or write a file with --save FILE", file=sys.stderr)
            return 3
    rec = rr.RecordingStream("ik-trace", recording_id=f"ik-trace-{args.model}-{time.time_ns()}")
    if args.save is not None:
        args.save.parent.mkdir(parents=True, exist_ok=True)
        rec.set_sinks(rr.FileSink(args.save))
    else:
        rec.set_sinks(rr.GrpcSink(viewer))
    if args.urdf is not None:
        extra = package_path_for(args.urdf)
        current = [p for p in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep) if p]
        os.environ["ROS_PACKAGE_PATH"] = os.pathsep.join(extra + current)
        try:
            args.urdf = resolved_urdf(args.urdf, args.package_dir)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    key = keys.stream(args.model, args.session, "ref")
    collector = _Collector()
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    sessions: dict[str, _SessionLog] = {}
    closed: set[str] = set()
    start = time.monotonic()
    with zenoh.open(zconf) as z:
        if args.urdf is None:
            preset = preset_urdf(z, args.model)
            args.urdf = None if preset is None else resolved_urdf(preset, [])
        sub = z.declare_subscriber(key, collector)
        print(f"tracing {key}", flush=True)
        while not stop.is_set():
            stop.wait(FLUSH_S)
            batch = collector.drain()
            by_sid: dict[str, list[tuple[int, dict[str, Any]]]] = {}
            for recv, m in batch:
                by_sid.setdefault(str(m.get("session", args.session)), []).append((recv, m))
            new = False
            for sid, items in by_sid.items():
                log = sessions.get(sid)
                if log is None:
                    names = [str(x) for x in items[0][1].get("name") or []]
                    names = names or [f"joint{i}" for i in range(len(items[0][1]["position"]))]
                    log = sessions[sid] = _SessionLog(rec, sid, names, args.urdf)
                    new = True
                log.log(items)
                if any(m.get("state") == "closed" for _, m in items):
                    closed.add(sid)
            if new:
                rec.send_blueprint(_blueprint(sessions))
            total = sum(s.count for s in sessions.values())
            if args.max_refs is not None and total >= args.max_refs:
                break
            if args.duration is not None and time.monotonic() - start >= args.duration:
                break
            if args.until_closed and sessions:
                silent = (time.monotonic_ns() - collector.last_ns) / 1e9 > 2.0
                if closed >= set(sessions) or silent:
                    break
        sub.undeclare()
    try:
        rec.flush(timeout_sec=2.0)
    except RuntimeError as exc:  # a viewer that went away while tracing
        print(f"ik trace: not every reference reached the sink: {exc}", file=sys.stderr)
        rr.unregister_shutdown()  # and do not wait for it again at exit
    else:
        rec.disconnect()
    summary = {
        "refs": sum(s.count for s in sessions.values()),
        "sessions": sorted(sessions),
        "gaps": sum(s.gaps for s in sessions.values()),
        "undecodable": collector.undecodable,
        "file": str(args.save) if args.save is not None else None,
    }
    print(json.dumps(summary), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Standalone entry point: ``python -m ik_client.trace_cli MODEL SESSION [options]``."""
    parser = argparse.ArgumentParser(prog="ik")
    sub = parser.add_subparsers(dest="command", required=True)
    add_trace_parser(sub)
    args = parser.parse_args(["trace", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
