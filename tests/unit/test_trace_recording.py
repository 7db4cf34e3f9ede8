"""The real Tracer and logger thread write an .rrd that rerun's own readers read back."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
import rerun as rr

from ik_service.diffik.session import TraceHeader
from ik_service.diffik.tick import DiffIK
from ik_service.models import Registry, model_from_urdf
from ik_service.models.robot import RobotModel
from ik_service.numerics.lie import quaternion
from ik_service.solver.types import IterationRecord, SolveResult, Status
from ik_service.trace import TraceConfig
from ik_service.trace.tracer import Tracer
from ik_service.wire import codec

from .streams import offer_target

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


OPENED_NS = 7_000_000_000


@pytest.fixture(scope="module")
def registry() -> Registry:
    reg = Registry.with_presets(["panda"])
    reg.add(model_from_urdf("twolink", TWO_LINK, "tool"))
    return reg


def records_for(
    robot: RobotModel, sid: str, n: int, rng: np.random.Generator
) -> tuple[list[tuple[Any, ...]], list[dict[str, Any]]]:
    """Session-like tick records: a random walk of the joints, the tip pose from Pinocchio's FK.

    Returns the records (``TICK_FIELDS`` tuples, as ``Session(on_tick=...)`` hands them over) and
    the values they encode, one dict per tick, for the assertions.
    """
    header = TraceHeader(
        sid, robot.id, robot.default_tip, robot.joint_names, OPENED_NS, DiffIK.condition,
        quaternion,
    )  # fmt: skip
    q = robot.mid_values()
    records, rows = [], []
    for k in range(n):
        q = np.clip(q + rng.normal(0.0, 0.01, robot.n), robot.lower, robot.upper)
        pose = robot.fk(q)
        quat = pin.Quaternion(pose.rotation).coeffs().tolist()
        has_target = k >= 5
        state = "idle" if k < 5 else ("tracking" if k < n - 10 else "halting")
        target = (
            SimpleNamespace(position=(pose.translation + 0.01).tolist(), orientation=quat)
            if has_target
            else None
        )
        row = {
            "tick": k + 1,
            "t": 0.002 * k,
            "stamp_ns": time.time_ns(),
            "state": state,
            "pos_err": float(rng.uniform(0, 0.05)) if has_target else math.nan,
            "rot_err": float(rng.uniform(0, 0.1)) if has_target else math.nan,
            "q": q.tolist(),
            "dq": rng.normal(0.0, 0.1, robot.n).tolist(),
            "lateness_ns": int(rng.integers(0, 100_000)),
            "target_age_s": 0.002 * (k - 5) if has_target else None,
            "cond": float(rng.uniform(1, 100)),
            "achieved": {"position": pose.translation.tolist(), "orientation": quat},
        }
        rows.append(row)
        records.append(
            (
                header, row["tick"], OPENED_NS + 2_000_000 * k, row["stamp_ns"], state,
                row["pos_err"] if has_target else None, row["rot_err"] if has_target else None,
                row["q"], row["dq"], row["lateness_ns"], row["target_age_s"], row["cond"], target,
                pose.copy(),
            )
        )  # fmt: skip
    return records, rows


def feed(tracer: Tracer, records: list[tuple[Any, ...]]) -> None:
    """Hand records to the tracer as the session manager wires it: ``Session(on_tick=hook)``."""
    header = records[0][0]
    hook = tracer.row_factory(header.model, header.session)
    for r in records:
        hook(r)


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


def test_session_records_and_solves_round_trip_through_an_rrd(
    registry: Registry, tmp_path: Path
) -> None:
    rng = np.random.default_rng(7)
    panda = registry.get("panda")
    records, rows = records_for(panda, "s1", 150, rng)
    cfg = TraceConfig(save_dir=tmp_path, run_name="run", flush_interval_s=0.05)
    with Tracer(cfg, registry.get) as tracer:
        # Feed in several bursts, as a session loop would, while the logger thread flushes in
        # between.
        for start in range(0, len(records), 40):
            feed(tracer, records[start : start + 40])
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
    np.testing.assert_allclose(
        [p[0] for p in pos],
        [1e3 * r["pos_err"] for r in rows],
        equal_nan=True,  # [mm]
    )
    _, rot = column(chunks, "/sessions/s1/error/rotation", "Scalars:scalars", "tick")
    np.testing.assert_allclose(
        [p[0] for p in rot],
        [math.degrees(r["rot_err"]) for r in rows],
        equal_nan=True,  # [deg]
    )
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
    records, rows = records_for(robot, "u1", 30, rng)
    cfg = TraceConfig(save_dir=tmp_path, per_session=True, run_name="run", flush_interval_s=5.0)
    with Tracer(cfg, registry.get) as tracer:
        feed(tracer, records[:-1])
        tracer.end_session("u1")
        assert tracer.flush()  # logs the records, the end is deferred by one flush
        feed(tracer, records[-1:])  # the race: a last record drained after the end was announced
        assert tracer.flush()  # logs it, then closes the file
        feed(tracer, [(records[-1][0], 999, *records[-1][2:])])  # after the close: not logged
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


def test_malformed_records_are_counted_not_fatal(registry: Registry, tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    good, _ = records_for(registry.get("panda"), "ok", 5, rng)
    bad_record = records_for(registry.get("panda"), "bad", 1, rng)[0][0]
    bad = (*bad_record[:7], [1.0], *bad_record[8:])  # q of the wrong length
    with Tracer(TraceConfig(save_dir=tmp_path, run_name="run"), registry.get) as tracer:
        feed(tracer, [bad])
        assert tracer.flush()
        feed(tracer, good)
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


def test_session_tick_records_round_trip_through_an_rrd(registry: Registry, tmp_path: Path) -> None:
    """The session's fast path (``on_tick=tracer.row_factory(...)``) logs what the session sent.

    A real session feeds tick records to a real Tracer (flushing between bursts, so state and
    condition number carry over batches); the .rrd read back must hold the errors, joints and
    states of the references it published, the lateness it was given, and the tip pose at the
    joints each tick linearised at (Pinocchio's FK).
    """
    from ik_service.diffik import Session, SessionParams
    from ik_service.solver.types import pose_to_lists
    from ik_service.trace.columns import columns_from_ticks

    panda = registry.get("panda")
    refs: list[dict[str, Any]] = []
    records: list[tuple[Any, ...]] = []
    clock = [1_000_000_000]
    cfg = TraceConfig(save_dir=tmp_path, run_name="run", flush_interval_s=5.0)
    with Tracer(cfg, registry.get) as tracer:
        hook = tracer.row_factory("panda", "f1")

        def on_tick(record: tuple[Any, ...]) -> None:
            records.append(record)
            hook(record)

        s = Session(
            "f1", "panda", panda, SessionParams(rate_hz=500, stale_timeout=0.04, halt_time=0.02),
            panda.mid_values(),
            publish_ref=lambda r: refs.append(codec.ref_message(r)),
            publish_status=lambda m: None, on_tick=on_tick,
            clock=lambda: clock[0],
        )  # fmt: skip
        p, o = pose_to_lists(panda.fk(panda.mid_values()))
        for k in range(150):
            if 5 <= k < 100:
                offer_target(s,
                    {"seq": k, "pose": {"position": [p[0], p[1] + 0.001 * k, p[2]],
                     "orientation": o}}
                )  # fmt: skip
            clock[0] += s.period_ns
            s.tick(lateness_ns=1_000 * k)
            if k % 37 == 36:
                assert tracer.flush()
    stats = tracer.stats()
    assert stats.rows_received == stats.rows_logged == len(refs) == len(records) == 150
    assert stats.errors == 0 and stats.rows_dropped == 0

    chunks = chunks_of(tmp_path / "run.rrd")
    root = "/sessions/f1"
    ticks, pos = column(chunks, f"{root}/error/position", "Scalars:scalars", "tick")
    assert ticks == [r["seq"] for r in refs] == list(range(1, 151))
    nan = math.nan
    np.testing.assert_allclose(
        [v[0] for v in pos],
        [nan if r["pos_err"] is None else 1e3 * r["pos_err"] for r in refs],
        rtol=1e-12,
    )  # [mm]
    _, cond = column(chunks, f"{root}/cond", "Scalars:scalars", "tick")
    expected_cond = columns_from_ticks(records).cond
    np.testing.assert_array_equal([v[0] for v in cond], expected_cond)
    assert np.isfinite(expected_cond[5:100]).all()
    _, q = column(chunks, f"{root}/joints/q", "Scalars:scalars", "tick")
    np.testing.assert_array_equal(q, [r["position"] for r in refs])
    _, late = column(chunks, f"{root}/timing/lateness", "Scalars:scalars", "tick")
    np.testing.assert_array_equal([v[0] for v in late], np.arange(150) * 1_000 / 1e9)
    _, states = column(chunks, f"{root}/state", "TextLog:text", "tick")
    assert [x[0].split(": ")[1] for x in states] == ["idle", "tracking", "halting", "halted"]
    changes = [
        r["state"] for i, r in enumerate(refs) if i == 0 or r["state"] != refs[i - 1]["state"]
    ]
    assert changes == ["idle", "tracking", "halting", "halted"]
    tf_ticks, ach = column(chunks, f"{root}/achieved", "Transform3D:translation", "tick")
    got = [(t, a[0]) for t, a in zip(tf_ticks, ach, strict=True) if a is not None]
    assert len(got) >= 150 // 10

    def linearised_at(tick: int) -> np.ndarray:
        """A tracking tick linearises before its step (the previous reference), others after."""
        i = tick - 1
        if refs[i]["state"] != "tracking":
            return np.asarray(refs[i]["position"])
        return np.asarray(refs[i - 1]["position"]) if i else panda.mid_values()

    np.testing.assert_allclose(
        [a for _, a in got], [panda.fk(linearised_at(t)).translation for t, _ in got], atol=1e-6
    )
