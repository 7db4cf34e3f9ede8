"""Your own robot end to end: a non-preset arm given with ``--urdf`` at start-up and another
registered with ``ik register`` are solved, streamed, traced with their meshes, and both survive a
restart with the same data directory.

The start-up arm is Kinova's Jaco (6 DoF, its tip from its SRDF); the registered one TIAGo with tip
``arm_7_link`` (a mobile manipulator: the head and wheel joints are locked, the torso and arm move).
Both URDFs are copies in the test's folder whose ``package://`` meshes resolve from
``--package-dir``. The service traces to a folder; its ``.rrd`` is read back for the meshes.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import zenoh
from conftest import PY, Service, zconf

pytestmark = pytest.mark.integration

pytest.importorskip("ik_service.wire.main")
from ik_client import IKClient  # noqa: E402
from ik_client.session import open_session  # noqa: E402
from ik_service.models import robots_dir  # noqa: E402

SHARE = robots_dir().parent.parent  # holds example-robot-data/robots/...
TIAGO_ARM = ["torso_lift_joint", *(f"arm_{i}_joint" for i in range(1, 8))]


def ik_cli(svc: Service, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [PY, "-m", "ik_client.cli", "--connect", svc.endpoint, *args],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def solve_one(ik: IKClient, model: str) -> list[float]:
    """Solve for the pose of a configuration within limits; the solution's joint values."""
    info = ik.describe(model)
    rng = np.random.default_rng(7)
    lo = np.array([max(j.lower, -2.0) for j in info.joints])
    hi = np.array([min(j.upper, 2.0) for j in info.joints])
    q = (lo + (hi - lo) * rng.uniform(0.25, 0.75, len(lo))).tolist()
    pose = ik.fk(model, q).pose
    r = ik.solve(model, pose, timeout_ms=5_000, rng_seed=1)
    assert r.success, (model, r.name, r.message)
    return list(r.positions)


def stream_briefly(z: zenoh.Session, ik: IKClient, model: str, start: list[float]) -> str:
    """A short session from ``start`` towards a target 2 cm away; its id."""
    info = ik.describe(model)
    pose = ik.fk(model, start).pose
    target = {"position": [p + 0.02 for p in pose.position], "orientation": pose.orientation}
    initial = {"name": info.joint_names, "position": start}
    with open_session(z, model, rate_hz=200, initial=initial) as s:
        for _ in range(30):
            s.send_target(target)
            refs = list(s.refs(timeout=0.05, max_count=5))
            assert all(r["name"] == info.joint_names for r in refs)
        got = list(s.refs(timeout=10.0, max_count=1))
        assert got, f"no reference from the session on {model}"
        return s.sid


def meshes_of(rrd: Path, sid: str) -> set[str]:
    """Links of session ``sid`` whose visual geometry holds a mesh blob in the recording."""
    out = set()
    prefix = f"/sessions/{sid}/robot/"
    for chunk in rr.chunk.RrdReader(rrd).stream().to_chunks():
        path = chunk.entity_path
        if path.startswith(prefix) and "/visual_geometries/" in path:
            if "Asset3D:blob" in chunk.to_record_batch().schema.names:
                out.add(path.split("/visual_geometries/")[1].split("/")[0])
    return out


def test_own_robots_are_solved_streamed_traced_and_survive_a_restart(tmp_path: Path) -> None:
    jaco = robots_dir() / "kinova_description"
    shutil.copy(jaco / "robots/kinova.urdf", tmp_path / "jaco.urdf")
    shutil.copy(jaco / "srdf/kinova.srdf", tmp_path / "jaco.srdf")
    shutil.copy(robots_dir() / "tiago_description/robots/tiago.urdf", tmp_path / "tiago.urdf")
    traces = tmp_path / "traces"
    start_up = ("--urdf", str(tmp_path / "jaco.urdf"), "--srdf", str(tmp_path / "jaco.srdf"),
                "--package-dir", str(SHARE))  # fmt: skip
    svc = Service(tmp_path, "--models", "panda", "--workers", "1", *start_up,
                  "--rerun-save", str(traces)).ready()  # fmt: skip
    try:
        cli_rrd = tmp_path / "cli.rrd"
        tracer = subprocess.Popen(
            [PY, "-m", "ik_client.trace_cli", "panda", "*", "--connect", svc.endpoint,
             "--save", str(cli_rrd), "--until-closed", "--duration", "60"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert tracer.stdout is not None
        assert "tracing" in tracer.stdout.readline()
        reg = ik_cli(svc, "register", str(tmp_path / "tiago.urdf"), "--tip", "arm_7_link",
                     "--package-dir", str(SHARE), "--json")  # fmt: skip
        assert reg.returncode == 0, reg.stderr
        assert [j["name"] for j in json.loads(reg.stdout)["joints"]] == TIAGO_ARM
        sids = {}
        with IKClient(svc.endpoint) as ik, zenoh.open(zconf(svc.endpoint)) as z:
            assert ik.describe("jaco").dof == 6
            for model in ("jaco", "tiago", "panda"):
                sids[model] = stream_briefly(z, ik, model, solve_one(ik, model))
        _, err = tracer.communicate(timeout=60)
        assert tracer.returncode == 0, err
    finally:
        if tracer.poll() is None:
            tracer.kill()
        assert svc.stop() == 0, svc.text()[-3000:]
    (rrd,) = sorted(traces.glob("*.rrd"))
    assert {"j2s6s200_link_base", "j2s6s200_link_4"} <= meshes_of(rrd, sids["jaco"])
    assert {"arm_1_link", "arm_6_link", "base_link"} <= meshes_of(rrd, sids["tiago"])
    # ik trace without --urdf drew the preset from the example-robot-data installed here.
    drawn = [c for c in rr.chunk.RrdReader(cli_rrd).stream().to_chunks()
             if c.entity_path.startswith(f"/urdf_{sids['panda']}/panda/visual_geometries/")
             and "Asset3D:blob" in c.to_record_batch().schema.names]  # fmt: skip
    assert drawn, "ik trace drew no panda mesh"

    again = Service(tmp_path, "--models", "panda", "--workers", "1", *start_up).ready()
    try:
        loaded = {r.get("model") for r in again.records() if r.get("msg") == "stored model loaded"}
        assert {"jaco", "tiago"} <= loaded
        assert any(r.get("msg") == "model from file unchanged" for r in again.records())
        with IKClient(again.endpoint) as ik:
            assert ik.describe("tiago").joint_names == TIAGO_ARM
            for model in ("jaco", "tiago"):
                solve_one(ik, model)
    finally:
        assert again.stop() == 0
