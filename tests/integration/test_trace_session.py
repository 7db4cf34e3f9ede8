"""A traced session end to end: ``ik-service --rerun-save`` and ``ik trace`` as real processes.

The service runs on a free loopback port with tracing to a folder; ``ik trace`` (the client tool,
``python -m ik_client.trace_cli``) follows the model's sessions from a third process; this test
process opens a session, streams a figure eight for 1.5 s and records every reference it receives
on zenoh. Both .rrd files are then read back with rerun's own reader and compared with what was
published, and ``rerun rrd verify`` must pass on them.
"""

from __future__ import annotations

import json
import math
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import rerun as rr
import zenoh
from conftest import free_port, poll, zconf

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable
RERUN = str(Path(PY).with_name("rerun"))

pytest.importorskip("ik_service.wire.main")
from ik_client.session import mid_limit_initial, open_session, request  # noqa: E402
from ik_service.models import PRESETS  # noqa: E402
from ik_service.models.catalogue import urdf_path  # noqa: E402


def lines_of(proc: subprocess.Popen[str], stream: str) -> queue.Queue[str]:
    q: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        for line in getattr(proc, stream):
            q.put(line)

    threading.Thread(target=pump, daemon=True).start()
    return q


def wait_line(q: queue.Queue[str], needle: str, timeout: float) -> str:
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        try:
            line = q.get(timeout=0.1)
        except queue.Empty:
            continue
        seen.append(line)
        if needle in line:
            return line
    raise AssertionError(f"no line with {needle!r} within {timeout} s; got {seen[-5:]}")


def column(path: Path, entity: str, component: str, index: str) -> dict[int, Any]:
    out: dict[int, Any] = {}
    for chunk in rr.chunk.RrdReader(path).stream().to_chunks():
        if chunk.entity_path != entity:
            continue
        rb = chunk.to_record_batch()
        if component in rb.schema.names:
            for i, v in zip(
                rb.column(index).to_pylist(), rb.column(component).to_pylist(), strict=True
            ):
                if v is not None:
                    out[i] = v
    return out


def entities(path: Path) -> set[str]:
    return {c.entity_path for c in rr.chunk.RrdReader(path).stream().to_chunks()}


def nan_if_none(x: Any) -> float:
    return math.nan if x is None else float(x)


def test_traced_session_matches_what_was_published(tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "traces"
    service = subprocess.Popen(
        [PY, "-m", "ik_service.wire.main", "--listen", ep, "--models", "panda", "--workers", "1",
         "--rerun-save", str(out), "--no-data-dir"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    cli = None
    try:
        wait_line(lines_of(service, "stderr"), '"ready"', 90)
        cli_file = tmp_path / "cli.rrd"
        cli = subprocess.Popen(
            [PY, "-m", "ik_client.trace_cli", "panda", "*", "--connect", ep,
             "--save", str(cli_file), "--until-closed", "--duration", "60",
             "--urdf", str(urdf_path(PRESETS["panda"].urdf))],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        cli_out = lines_of(cli, "stdout")
        wait_line(cli_out, "tracing ik/v1/panda/sess/*/ref", 30)

        published: dict[int, dict[str, Any]] = {}
        lock = threading.Lock()

        def on_ref(sample: zenoh.Sample) -> None:
            msg = msgpack.unpackb(sample.payload.to_bytes())
            with lock:
                published[msg["seq"]] = msg

        with zenoh.open(zconf(ep)) as z:
            solves = [
                request(
                    z,
                    "ik/v1/panda/svc/solve",
                    {"v": 1, "request_id": f"t-{i}", "target": {"position": [0.4, 0.1 * i, 0.5],
                     "orientation": [1, 0, 0, 0]}, "rng_seed": i},
                    timeout=30,
                )
                for i in range(3)
            ]  # fmt: skip
            sub = z.declare_subscriber("ik/v1/panda/sess/*/ref", on_ref)
            with open_session(
                z, "panda", rate_hz=500, tau=0.05, initial=mid_limit_initial(z, "panda")
            ) as s:
                sid = s.sid
                assert s.pose is not None
                c, quat = s.pose["position"], s.pose["orientation"]
                w = 2 * math.pi / 1.5
                t0 = time.monotonic()
                pace = threading.Event()
                # 1.5 s of the eight, longer on a loaded machine until 400 refs were seen here.
                while (t := time.monotonic() - t0) < 1.5 or (len(published) < 400 and t < 30):
                    pos = [c[0], c[1] + 0.05 * math.sin(w * t), c[2] + 0.025 * math.sin(2 * w * t)]
                    twist = [
                        0.0,
                        0.05 * w * math.cos(w * t),
                        0.05 * w * math.cos(2 * w * t),
                        0,
                        0,
                        0,
                    ]
                    s.send_target({"position": pos, "orientation": quat}, twist)
                    pace.wait(0.01)
            # After close the service publishes no more refs; wait until the stream is quiet.
            count = [-1]

            def quiet() -> bool:
                with lock:
                    n = len(published)
                was, count[0] = count[0], n
                return n > 0 and n == was

            poll(quiet, 10, "the end of the ref stream")
            sub.undeclare()

        summary = json.loads(wait_line(cli_out, '"refs"', 30))
        assert cli.wait(timeout=30) == 0
        service.send_signal(signal.SIGTERM)
        assert service.wait(timeout=60) == 0
    finally:
        for p in (cli, service):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(timeout=10)

    # Refs are published with congestion control DROP: under load this process may miss a few.
    seqs = sorted(published)
    assert len(seqs) > 300
    files = sorted(out.glob("*.rrd"))
    assert len(files) == 1
    rrd = files[0]
    for path in (rrd, cli_file):
        verify = subprocess.run(
            [RERUN, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120
        )
        assert verify.returncode == 0, verify.stderr

    # The service's trace: one row per tick, the same errors as the published references.
    logged_pos = column(rrd, f"/sessions/{sid}/error/position", "Scalars:scalars", "tick")
    logged_rot = column(rrd, f"/sessions/{sid}/error/rotation", "Scalars:scalars", "tick")
    logged_q = column(rrd, f"/sessions/{sid}/joints/q", "Scalars:scalars", "tick")
    # Every tick is in the trace, numbered as on the wire; what zenoh delivered here is a subset
    # (all of it but a few dropped refs), with the same values.
    ticks = sorted(logged_pos)
    assert ticks == list(range(1, ticks[-1] + 1))
    # DROP on a loaded machine loses some refs on the way to this process, never in the trace.
    assert set(seqs) <= set(ticks) and len(seqs) >= 0.5 * len(ticks)
    assert ticks[-1] - seqs[-1] <= 0.02 * len(ticks)
    np.testing.assert_allclose(
        [logged_pos[k][0] for k in seqs],
        [1e3 * nan_if_none(published[k]["pos_err"]) for k in seqs],  # [mm]
        rtol=1e-12, equal_nan=True,
    )  # fmt: skip
    np.testing.assert_allclose(
        [logged_rot[k][0] for k in seqs],
        [math.degrees(nan_if_none(published[k]["rot_err"])) for k in seqs],  # [deg]
        rtol=1e-12, equal_nan=True,
    )  # fmt: skip
    np.testing.assert_allclose(
        [logged_q[k] for k in seqs], [published[k]["position"] for k in seqs]
    )
    tracking = [k for k in seqs if published[k]["state"] == "tracking"]
    assert tracking, "the session never tracked"
    states = column(rrd, f"/sessions/{sid}/state", "TextLog:text", "tick")
    assert any(t[0].endswith(": tracking") for t in states.values())

    # The robot from its URDF: visual meshes of every link and moving joints.
    names = entities(rrd)
    visual = {
        e.split("/")[6]
        for e in names
        if e.startswith(f"/sessions/{sid}/robot/panda/visual_geometries/")
    }
    assert {f"panda_link{i}" for i in range(8)} | {"panda_hand"} <= visual
    assert column(rrd, f"/sessions/{sid}/joint_tf", "Transform3D:child_frame", "tick")
    assert column(rrd, f"/sessions/{sid}/target", "Transform3D:translation", "tick")

    # Solves: a convergence trace per request, the summary on the request timeline.
    texts = column(rrd, "/solves/panda/result/log", "TextLog:text", "request")
    assert len(texts) == len(solves) == 3
    assert all(": solved in " in t[0] for t in texts.values())
    conv = column(
        rrd, "/solves/panda/convergence/position_error", "Scalars:scalars", "solver_iteration"
    )
    iters = column(rrd, "/solves/panda/result/iterations", "Scalars:scalars", "request")
    restarts = column(rrd, "/solves/panda/result/restarts", "Scalars:scalars", "request")
    n_iter = sum(int(v[0]) for v in iters.values())
    attempts = sum(int(v[0]) + 1 for v in restarts.values())
    # One record per iteration, plus at most the starting point of each attempt.
    assert 0 < n_iter <= len(conv) <= n_iter + attempts
    assert [r["iterations"] for r in solves] == [int(iters[k][0]) for k in sorted(iters)]
    residual = column(rrd, "/solves/panda/result/position_residual", "Scalars:scalars", "request")
    np.testing.assert_allclose(
        [residual[k][0] for k in sorted(residual)], [r["residual"]["position"] for r in solves]
    )

    # ik trace: what another process saw equals what the service logged.
    assert summary["sessions"] == [sid] and summary["undecodable"] == 0
    cli_pos = column(cli_file, f"/refs/{sid}/error/position", "Scalars:scalars", "seq")
    assert len(cli_pos) == summary["refs"] and set(cli_pos) <= set(ticks)
    assert len(cli_pos) >= 0.95 * len(ticks)
    np.testing.assert_allclose(
        [cli_pos[k][0] for k in sorted(cli_pos)],
        [logged_pos[k][0] for k in sorted(cli_pos)],
        rtol=1e-12, equal_nan=True,
    )  # fmt: skip
    # ... and drew the robot from the URDF given, meshes resolved, joints moved by the refs.
    cli_names = entities(cli_file)
    assert any(e.startswith(f"/urdf_{sid}/panda/visual_geometries/panda_link7") for e in cli_names)
    moved = column(cli_file, f"/refs/{sid}/joint_tf/panda_joint1", "Transform3D:quaternion", "seq")
    assert sorted(moved) == sorted(cli_pos)
