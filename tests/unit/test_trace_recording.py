"""The real Tracer and logger thread write an .rrd that rerun's own readers read back."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
import rerun as rr
from hypothesis import given, settings
from hypothesis import strategies as st

from ik_service.models import Registry, model_from_urdf
from ik_service.models.robot import RobotModel
from ik_service.solver.types import IterationRecord, SolveResult, Status
from ik_service.trace import TraceConfig
from ik_service.trace.tracer import Tracer

TWO_LINK = """<?xml version="1.0"?>
<robot name="two_link">
  <link name="base"/>
  <link name="l1"/>
  <link name="l2"/>
  <link name="tool"/>
  <joint name="a" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="1" velocity="2"/></joint>
  <joint name="b" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.3 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="1" velocity="2"/></joint>
  <joint name="t" type="fixed"><parent link="l2"/><child link="tool"/>
    <origin xyz="0.2 0 0"/></joint>
</robot>
"""


_PANDA = Registry.with_presets(["panda"]).get("panda")


@pytest.fixture(scope="module")
def registry() -> Registry:
    reg = Registry.with_presets(["panda"])
    reg.add(model_from_urdf("twolink", TWO_LINK, "tool"))
    return reg


def rows_for(robot: RobotModel, sid: str, n: int, rng: np.random.Generator) -> list[dict[str, Any]]:
    """Session-like rows: a random walk of the joints, the tip pose from Pinocchio's FK."""
    q = robot.mid_values()
    rows = []
    for k in range(n):
        q = np.clip(q + rng.normal(0.0, 0.01, robot.n), robot.lower, robot.upper)
        pose = robot.fk(q)
        quat = pin.Quaternion(pose.rotation).coeffs().tolist()
        has_target = k >= 5
        state = "idle" if k < 5 else ("tracking" if k < n - 10 else "halting")
        rows.append(
            {
                "session": sid,
                "model": robot.id,
                "tick": k + 1,
                "t": 0.002 * k,
                "stamp_ns": time.time_ns(),
                "state": state,
                "pos_err": float(rng.uniform(0, 0.05)) if has_target else math.nan,
                "rot_err": float(rng.uniform(0, 0.1)) if has_target else math.nan,
                "q": q.tolist(),
                "dq": rng.normal(0.0, 0.1, robot.n).tolist(),
                "joint_names": robot.joint_names,
                "lateness_s": float(rng.uniform(0, 1e-4)),
                "target_age_s": 0.002 * (k - 5) if has_target else None,
                "cond": float(rng.uniform(1, 100)),
                "target": {"position": (pose.translation + 0.01).tolist(), "orientation": quat}
                if has_target
                else None,
                "achieved": {"position": pose.translation.tolist(), "orientation": quat},
                "tip": robot.default_tip,
            }
        )
    return rows


def chunks_of(path: Path) -> dict[str, list[Any]]:
    out: dict[str, list[Any]] = {}
    for chunk in rr.chunk.RrdReader(path).stream().to_chunks():
        out.setdefault(chunk.entity_path, []).append(chunk)
    return out


def column(
    chunks: dict[str, list[Any]], entity: str, name: str, index: str
) -> tuple[list[int], list[Any]]:
    """Values of one component column of an entity, sorted by a sequence timeline."""
    pairs: list[tuple[int, Any]] = []
    for chunk in chunks.get(entity, []):
        rb = chunk.to_record_batch()
        if name not in rb.schema.names:
            continue
        idx = rb.column(index).to_pylist()
        pairs.extend(zip(idx, rb.column(name).to_pylist(), strict=True))
    pairs.sort(key=lambda p: p[0])
    return [p[0] for p in pairs], [p[1] for p in pairs]


def rerun_cli() -> str:
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else (shutil.which("rerun") or "rerun")


def test_session_rows_and_solves_round_trip_through_an_rrd(
    registry: Registry, tmp_path: Path
) -> None:
    rng = np.random.default_rng(7)
    panda = registry.get("panda")
    rows = rows_for(panda, "s1", 150, rng)
    cfg = TraceConfig(save_dir=tmp_path, run_name="run", flush_interval_s=0.05)
    with Tracer(cfg, registry.get) as tracer:
        # Feed from another thread in several bursts, as a session loop would, while the logger
        # thread flushes in between.
        for start in range(0, len(rows), 40):
            for r in rows[start : start + 40]:
                tracer.on_row(r)
            assert tracer.flush()
        trace = [
            IterationRecord(a, 10.0 ** -(i % 6), 2 * 10.0 ** -(i % 6), 1e-3 * (i + 1))
            for i, a in enumerate([0] * 6 + [1] * 6)
        ]
        result = SolveResult(
            panda.joint_names,
            panda.mid_values(),
            Status.SOLVED,
            1e-6,
            2e-6,
            12,
            1,
            4e-4,
            panda.default_tip,
            trace,
        )
        tracer.log_solve("panda", 3, result, panda.fk(panda.random_values(rng)))
        failed = SolveResult(
            panda.joint_names,
            panda.mid_values(),
            Status.TIMED_OUT,
            0.1,
            0.2,
            7,
            0,
            5e-3,
            panda.default_tip,
            trace[:7],
        )
        tracer.log_solve("panda", 4, failed, None)
    stats = tracer.stats()
    assert stats.rows_received == stats.rows_logged == len(rows)
    assert stats.rows_dropped == 0 and stats.errors == 0 and stats.solves_logged == 2
    path = tmp_path / "run.rrd"
    assert stats.files == [path] and path.is_file()

    verify = subprocess.run(
        [rerun_cli(), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120
    )
    assert verify.returncode == 0, verify.stderr

    chunks = chunks_of(path)
    ticks, pos = column(chunks, "/sessions/s1/error/position", "Scalars:scalars", "tick")
    assert len(ticks) == len(rows)
    assert ticks == [r["tick"] for r in rows]
    np.testing.assert_allclose([p[0] for p in pos], [r["pos_err"] for r in rows], equal_nan=True)
    _, rot = column(chunks, "/sessions/s1/error/rotation", "Scalars:scalars", "tick")
    np.testing.assert_allclose([p[0] for p in rot], [r["rot_err"] for r in rows], equal_nan=True)
    _, q = column(chunks, "/sessions/s1/joints/q", "Scalars:scalars", "tick")
    np.testing.assert_allclose(q, [r["q"] for r in rows])
    age_ticks, age = column(chunks, "/sessions/s1/timing/target_age", "Scalars:scalars", "tick")
    logged = [(t, a[0]) for t, a in zip(age_ticks, age, strict=True) if a is not None]
    expected = [(r["tick"], r["target_age_s"]) for r in rows if r["target_age_s"] is not None]
    assert [t for t, _ in logged] == [t for t, _ in expected]
    np.testing.assert_allclose([a for _, a in logged], [a for _, a in expected])
    _, states = column(chunks, "/sessions/s1/state", "TextLog:text", "tick")
    assert [s[0].split(": ")[1] for s in states] == ["idle", "tracking", "halting"]

    # The URDF: visual meshes of every panda link under the session, joints driven per tick.
    visual = [e for e in chunks if e.startswith("/sessions/s1/robot/panda/visual_geometries/")]
    links = {e.split("/")[6] for e in visual}
    assert {f"panda_link{i}" for i in range(8)} <= links and "panda_hand" in links
    assert any(
        "Asset3D:blob" in c.to_record_batch().schema.names for e in visual for c in chunks[e]
    )
    # 3D at robot_rate_hz (50 Hz): the first row of every 20 ms slot of session time.
    slots = [int(np.floor(r["t"] * 50.0)) for r in rows]
    ticks_3d = [r["tick"] for i, r in enumerate(rows) if i == 0 or slots[i] != slots[i - 1]]
    tf_ticks, child = column(chunks, "/sessions/s1/joint_tf", "Transform3D:child_frame", "tick")
    n_j = len(panda.joint_names)
    assert tf_ticks == [t for t in ticks_3d for _ in range(n_j)]
    assert [c[0] for c in child[:n_j]] == [f"s1/panda_link{i + 1}" for i in range(n_j)]
    _, achieved = column(chunks, "/sessions/s1/achieved", "Transform3D:translation", "tick")
    achieved = [a for a in achieved if a is not None]
    by_tick = {r["tick"]: r for r in rows}
    np.testing.assert_allclose(
        [a[0] for a in achieved], [by_tick[t]["achieved"]["position"] for t in ticks_3d], atol=1e-6
    )

    # Solves: the convergence trace per iteration, the summary per request.
    it, perr = column(
        chunks, "/solves/panda/convergence/position_error", "Scalars:scalars", "solver_iteration"
    )
    assert it == list(range(12 + 7))
    np.testing.assert_allclose([p[0] for p in perr], [r.position_error for r in trace + trace[:7]])
    req, status = column(chunks, "/solves/panda/result/status", "Scalars:scalars", "request")
    assert req == [3, 4] and [s[0] for s in status] == [0.0, 2.0]
    _, text = column(chunks, "/solves/panda/result/log", "TextLog:text", "request")
    assert "solved" in text[0][0] and "timed_out" in text[1][0]


def test_uploaded_model_gets_a_skeleton_and_per_session_files(
    registry: Registry, tmp_path: Path
) -> None:
    rng = np.random.default_rng(3)
    robot = registry.get("twolink")
    rows = rows_for(robot, "u1", 30, rng)
    cfg = TraceConfig(save_dir=tmp_path, per_session=True, run_name="run", flush_interval_s=5.0)
    with Tracer(cfg, registry.get) as tracer:
        for r in rows[:-1]:
            tracer.on_row(r)
        tracer.end_session("u1")
        assert tracer.flush()  # logs the rows, the end is deferred by one flush
        tracer.on_row(rows[-1])  # the race: a last row drained after the end was announced
        assert tracer.flush()  # logs it, then closes the file
        tracer.on_row(dict(rows[-1], tick=999))  # after the close: counted, not logged
        assert tracer.flush()
    assert tracer.stats().late_rows == 1
    assert tracer.stats().rows_logged == len(rows)
    session_file = tmp_path / "session-u1.rrd"
    assert tracer.stats().files == [tmp_path / "run.rrd", session_file]
    chunks = chunks_of(session_file)
    ticks, strips = column(chunks, "/sessions/u1/robot/skeleton", "LineStrips3D:strips", "tick")
    assert ticks == [r["tick"] for r in rows][::10]  # 3D at 50 Hz of 500 Hz ticks
    # base, joint a, joint b, tool: the last point is the tip, equal to the row's achieved pose.
    last = np.asarray(strips[-1][0])
    assert last.shape == (4, 3)
    np.testing.assert_allclose(last[-1], rows[::10][-1]["achieved"]["position"], atol=1e-6)
    assert "/sessions/u1/error/position" not in chunks_of(tmp_path / "run.rrd")


def test_malformed_rows_are_counted_not_fatal(registry: Registry, tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    good = rows_for(registry.get("panda"), "ok", 5, rng)
    bad = dict(good[0], session="bad", q=[1.0])
    with Tracer(TraceConfig(save_dir=tmp_path, run_name="run"), registry.get) as tracer:
        tracer.on_row(bad)
        assert tracer.flush()
        for r in good:
            tracer.on_row(r)
        assert tracer.flush()
        tracer.log_solve(
            "nosuchmodel", 0, SolveResult([], np.zeros(0), Status.SOLVED, 0, 0, 0, 0, 0, "x")
        )
        assert tracer.flush()
    stats = tracer.stats()
    assert stats.errors == 2 and stats.rows_logged == 5


def test_tracer_needs_a_sink() -> None:
    with pytest.raises(ValueError, match="sink"):
        Tracer(TraceConfig())


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_joint_transforms_match_rerun_urdf_joint_model(seed: int) -> None:
    """The vectorised joint transforms equal the SDK's own ``UrdfJoint.compute_transform``."""
    import rerun.urdf as rru

    from ik_service.trace import adapter
    from ik_service.trace.tracer import urdf_file_of

    panda = _PANDA
    urdf = urdf_file_of(panda)
    assert urdf is not None
    rec = rr.RecordingStream("test", recording_id="x")  # buffered, never sent anywhere
    view = adapter.RobotView(rec, "t", "p/", panda, urdf)
    tree = rru.UrdfTree.from_file_path(urdf, frame_prefix="p/")
    q = np.stack([panda.random_values(np.random.default_rng(seed + k)) for k in range(3)])
    trans, quat = view.joint_transforms(q)
    n_j = len(view.joints)
    for k in range(q.shape[0]):
        for j, spec in enumerate(view.joints):
            ref = tree.get_joint_by_name(spec.name).compute_transform(
                float(q[k, spec.column]), clamp=False
            )
            t_ref = np.asarray(ref.translation.as_arrow_array().to_pylist()[0])
            q_ref = np.asarray(ref.quaternion.as_arrow_array().to_pylist()[0])
            np.testing.assert_allclose(trans[k * n_j + j], t_ref, atol=1e-6)
            # q and -q are the same rotation
            assert (
                min(
                    np.abs(quat[k * n_j + j] - q_ref).max(), np.abs(quat[k * n_j + j] + q_ref).max()
                )
                < 1e-6
            )


def test_session_tick_records_round_trip_through_an_rrd(registry: Registry, tmp_path: Path) -> None:
    """The session's fast path (``on_tick=tracer.row_factory(...)``) logs what its rows hold.

    A real session feeds tick records to a real Tracer (flushing between bursts, so state and
    condition number carry over batches) and, for comparison, dict rows to a list; the .rrd read
    back must hold the dict rows' values.
    """
    from ik_service.diffik import Session, SessionParams
    from ik_service.solver.types import pose_to_lists

    panda = registry.get("panda")
    rows: list[dict[str, Any]] = []
    clock = [1_000_000_000]
    cfg = TraceConfig(save_dir=tmp_path, run_name="run", flush_interval_s=5.0)
    with Tracer(cfg, registry.get) as tracer:
        s = Session(
            "f1", "panda", panda, SessionParams(rate_hz=500, stale_timeout=0.04, halt_time=0.02),
            publish_ref=lambda m: None, publish_status=lambda m: None, on_row=rows.append,
            on_tick=tracer.row_factory("panda", "f1"), clock=lambda: clock[0],
        )  # fmt: skip
        p, o = pose_to_lists(panda.fk(panda.mid_values()))
        for k in range(150):
            if 5 <= k < 100:
                s.offer_target(
                    {"seq": k, "pose": {"position": [p[0], p[1] + 0.001 * k, p[2]],
                     "orientation": o}}
                )  # fmt: skip
            clock[0] += s.period_ns
            s.tick(lateness_ns=1_000 * k)
            if k % 37 == 36:
                assert tracer.flush()
    stats = tracer.stats()
    assert stats.rows_received == stats.rows_logged == len(rows) == 150
    assert stats.errors == 0 and stats.rows_dropped == 0

    chunks = chunks_of(tmp_path / "run.rrd")
    root = "/sessions/f1"
    ticks, pos = column(chunks, f"{root}/error/position", "Scalars:scalars", "tick")
    assert ticks == [r["tick"] for r in rows] == list(range(1, 151))
    np.testing.assert_array_equal([v[0] for v in pos], [r["pos_err"] for r in rows])
    _, cond = column(chunks, f"{root}/cond", "Scalars:scalars", "tick")
    np.testing.assert_array_equal([v[0] for v in cond], [r["cond"] for r in rows])
    assert np.isfinite([r["cond"] for r in rows[5:100]]).all()
    _, q = column(chunks, f"{root}/joints/q", "Scalars:scalars", "tick")
    np.testing.assert_array_equal(q, [r["q"] for r in rows])
    _, late = column(chunks, f"{root}/timing/lateness", "Scalars:scalars", "tick")
    np.testing.assert_array_equal([v[0] for v in late], [r["lateness_s"] for r in rows])
    _, states = column(chunks, f"{root}/state", "TextLog:text", "tick")
    assert [x[0].split(": ")[1] for x in states] == ["idle", "tracking", "halting", "halted"]
    tf_ticks, ach = column(chunks, f"{root}/achieved", "Transform3D:translation", "tick")
    by_tick = {r["tick"]: r for r in rows}
    got = [(t, a[0]) for t, a in zip(tf_ticks, ach, strict=True) if a is not None]
    assert len(got) >= 150 // 10
    np.testing.assert_allclose(
        [a for _, a in got], [by_tick[t]["achieved"]["position"] for t, _ in got], atol=1e-6
    )
