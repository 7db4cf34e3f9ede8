"""A trace written with the pinned rerun-sdk and read back: the .rrd holds the values sent.

This is what keeps an SDK bump, or a change of the entity layout, from silently emptying a plot:
the tracer's own views write a real .rrd (a panda session over two flushes and two solves), rerun's
own reader (``rr.chunk.RrdReader``) reads it back, and every series, state line, pose, trail and
joint transform must hold what was sent; the joint transforms, composed with the URDF's fixed ones
along the chain, must put the tip where Pinocchio's forward kinematics puts it; and every plot of
the default blueprint must have data.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pyarrow as pa
import pytest
import rerun as rr
import rerun.urdf as rru

from ik_service.models import Registry
from ik_service.models.robot import RobotModel
from ik_service.solver.types import IterationRecord, SolveResult, Status, pose_to_lists
from ik_service.trace import blueprints
from ik_service.trace.columns import SessionColumns
from ik_service.trace.recording import Recording, ensure_package_path
from ik_service.trace.robot import urdf_file_of
from ik_service.trace.views import SessionView, SolveView

RATE_HZ = 500.0
N = 60  # ticks per flush: 3D at 50 Hz draws every 10th


def session_columns(
    robot: RobotModel, first: int, n: int, previous: str | None, rng: np.random.Generator
) -> SessionColumns:
    """Ticks ``first .. first + n - 1`` of a session with known values (tip poses from FK).

    States: idle before tick 5, tracking to tick 99, halting from tick 100; ``previous`` is the
    state of the tick before ``first``.
    """
    q = np.stack([robot.random_values(rng) for _ in range(n)])
    poses = [pose_to_lists(robot.fk(row)) for row in q]
    ticks = np.arange(first, first + n, dtype=np.int64)
    has_target = ticks >= 5
    target_rows = np.flatnonzero(has_target)
    states = ["idle" if k < 5 else "tracking" if k < 100 else "halting" for k in ticks]
    state_rows = [i for i, s in enumerate(states) if s != (states[i - 1] if i else previous)]
    return SessionColumns(
        session="s1",
        model=robot.id,
        tip=robot.default_tip,
        joint_names=robot.joint_names,
        tick=ticks,
        t=(ticks - 1) / RATE_HZ,
        stamp_ns=1_700_000_000_000_000_000 + 2_000_000 * ticks,
        pos_err=np.where(has_target, rng.uniform(0, 0.05, n), math.nan),
        rot_err=np.where(has_target, rng.uniform(0, 0.1, n), math.nan),
        lateness_s=rng.uniform(0, 1e-4, n),
        cond=rng.uniform(1, 100, n),
        q=q,
        dq=rng.normal(0, 0.1, q.shape),
        achieved_pos=np.array([p for p, _ in poses]),
        achieved_quat=np.array([o for _, o in poses]),
        age_rows=target_rows,
        target_age_s=rng.uniform(0, 0.01, target_rows.size),
        target_rows=target_rows,
        target_pos=np.array([poses[i][0] for i in target_rows]).reshape(-1, 3) + 0.01,
        target_quat=np.array([poses[i][1] for i in target_rows]).reshape(-1, 4),
        state_rows=state_rows,
        states=[states[i] for i in state_rows],
    )


class Store:
    """The chunks of a recording by entity, and one component's rows by a timeline."""

    def __init__(self, path: Path) -> None:
        reader = rr.chunk.RrdReader(path)
        self.chunks: dict[str, list[Any]] = {}
        for chunk in reader.stream().to_chunks():
            self.chunks.setdefault(chunk.entity_path, []).append(chunk)
        self.blueprint = [c for c in reader.stream(store=reader.blueprints()[-1]).to_chunks()]

    def rows(self, entity: str, component: str, index: str | None = None) -> list[tuple[Any, Any]]:
        """``(index value, component value)`` rows, sorted by the index (static: index None)."""
        out = []
        for chunk in self.chunks.get(entity, []):
            rb = chunk.to_record_batch()
            if component not in rb.schema.names:
                continue
            values = rb.column(component).to_pylist()
            if index is None:
                assert chunk.is_static, entity
                out += [(None, v) for v in values]
                continue
            times = rb.column(index)
            if not pa.types.is_integer(times.type):
                times = times.cast(pa.int64())
            out += [(t, v) for t, v in zip(times.to_pylist(), values, strict=True) if v is not None]
        return sorted(out, key=lambda r: r[0] if r[0] is not None else 0)

    def values(self, entity: str, component: str, index: str) -> tuple[list[Any], np.ndarray]:
        rows = self.rows(entity, component, index)
        return [t for t, _ in rows], np.array([v for _, v in rows], dtype=np.float64)


def se3(translation: Any, quaternion: Any) -> pin.SE3:
    return pin.XYZQUATToSE3(np.concatenate([translation, quaternion]).astype(np.float64))


def same_rotation(a: np.ndarray, b: np.ndarray, atol: float) -> bool:
    """Quaternions a, b (x, y, z, w) of one rotation (q and -q)."""
    return min(np.abs(a - b).max(), np.abs(a + b).max()) < atol


TF = ("child_frame", "parent_frame", "translation", "quaternion")


def transforms(store: Store, entity: str, index: str | None = None, at: int | None = None) -> list:
    """``(child, parent, translation, quaternion)`` of the Transform3D rows of an entity.

    Static rows when ``index`` is None, else the rows at ``index == at``.
    """
    columns = [
        [v for t, v in store.rows(entity, f"Transform3D:{c}", index) if index is None or t == at]
        for c in TF
    ]
    return [(c[0], p[0], t[0], q[0]) for c, p, t, q in zip(*columns, strict=True)]


def link_pose(store: Store, root: str, at: int, index: str, link: str, base: str) -> pin.SE3:
    """Pose of frame ``link`` in frame ``base``: the transforms logged under ``root`` composed.

    The moving joints' transforms at ``index == at`` (``joint_tf``) take precedence over the
    URDF's static ones (``tf_static``, which the loader logs for every joint at zero) and the
    locked joints' (``locked_tf``).
    """
    parent_of: dict[str, tuple[str, pin.SE3]] = {}
    statics = [e for e in store.chunks if e == f"/{root}/tf_static" or f"/{root}/locked_tf/" in e]
    moving = transforms(store, f"/{root}/joint_tf", index, at)
    assert moving, f"no joint transforms at {index} {at}"
    for child, parent, t, q in [r for e in statics for r in transforms(store, e)] + moving:
        parent_of[child] = (parent, se3(t, q))
    pose, frame = pin.SE3.Identity(), link
    while frame != base:
        parent, placement = parent_of[frame]
        pose, frame = placement * pose, parent
    return pose


@pytest.fixture(scope="module")
def panda() -> RobotModel:
    return Registry.with_presets(["panda"]).get("panda")


@pytest.fixture(scope="module")
def trace(panda: RobotModel, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Write the trace once: two flushes of a session, two solves, the blueprint."""
    from ik_service.models.catalogue import robots_dir

    ensure_package_path(robots_dir().parent.parent)
    rng = np.random.default_rng(11)
    path = tmp_path_factory.mktemp("rrd") / "trace.rrd"
    rec = Recording("ik-service-test", "trace", file=path)
    urdf = urdf_file_of(panda)
    session = SessionView(rec.rec, "s1", panda, urdf, panda.joint_names, robot_rate_hz=50.0)
    flushes = [session_columns(panda, 1, N, None, rng)]
    flushes.append(session_columns(panda, N + 1, N, flushes[0].last_state, rng))
    for cols in flushes:
        session.send(cols)
    solves = SolveView(rec.rec, panda, urdf)
    records = [IterationRecord(k // 4, 10.0**-k, 2 * 10.0**-k, 1e-3 * (k + 1)) for k in range(8)]
    results = []
    first = 0
    for request, status in enumerate((Status.SOLVED, Status.TIMED_OUT)):
        res = SolveResult(panda.joint_names, panda.random_values(rng), status, 1e-6 * (request + 1),
                          2e-6, 8, 1, 4e-4, panda.default_tip, records)  # fmt: skip
        first += solves.send(request, first, res, panda.fk(panda.random_values(rng)))
        results.append(res)
    rec.send_blueprint(
        blueprints.layout([blueprints.session_tab(session), blueprints.solve_tab(solves)], "tick")
    )
    rec.close()
    return {"store": Store(path), "flushes": flushes, "results": results, "records": records}


def cat(flushes: list[SessionColumns], name: str) -> np.ndarray:
    return np.concatenate([getattr(c, name) for c in flushes])


def test_series_hold_every_tick_on_every_timeline(trace: dict[str, Any]) -> None:
    store, flushes = trace["store"], trace["flushes"]
    ticks = cat(flushes, "tick").tolist()
    for entity, name, scale in (
        ("error/position", "pos_err", 1e3),  # [mm]
        ("error/rotation", "rot_err", 180 / math.pi),  # [deg]
        ("timing/lateness", "lateness_s", 1.0), ("cond", "cond", 1.0), ("joints/q", "q", 1.0),
        ("joints/dq", "dq", 1.0),
    ):  # fmt: skip
        logged_ticks, values = store.values(f"/sessions/s1/{entity}", "Scalars:scalars", "tick")
        assert logged_ticks == ticks, entity
        expected = cat(flushes, name) * scale
        np.testing.assert_allclose(values.reshape(expected.shape), expected, rtol=1e-12,
                                   err_msg=entity)  # fmt: skip
    t_ns, _ = store.values("/sessions/s1/error/position", "Scalars:scalars", "session_time")
    assert t_ns == np.round(cat(flushes, "t") * 1e9).astype(np.int64).tolist()
    stamps, _ = store.values("/sessions/s1/error/position", "Scalars:scalars", "time")
    assert stamps == cat(flushes, "stamp_ns").tolist()
    # The target age only where there was a target.
    age_ticks, ages = store.values("/sessions/s1/timing/target_age", "Scalars:scalars", "tick")
    assert age_ticks == [t for t in ticks if t >= 5]
    np.testing.assert_array_equal(ages[:, 0], cat(flushes, "target_age_s"))


def test_states_are_a_line_at_each_change(trace: dict[str, Any]) -> None:
    rows = trace["store"].rows("/sessions/s1/state", "TextLog:text", "tick")
    assert [(t, v[0]) for t, v in rows] == [
        (1, "tick 1: idle"), (5, "tick 5: tracking"), (100, "tick 100: halting")
    ]  # fmt: skip


def test_poses_and_trails_at_the_robot_rate(trace: dict[str, Any]) -> None:
    store, flushes = trace["store"], trace["flushes"]
    ticks = cat(flushes, "tick")
    drawn = ticks[(ticks - 1) % 10 == 0]  # the first tick of every 20 ms slot
    at, pos = store.values("/sessions/s1/achieved", "Transform3D:translation", "tick")
    assert at == drawn.tolist()
    rows = drawn - 1
    np.testing.assert_allclose(pos[:, 0], cat(flushes, "achieved_pos")[rows], atol=1e-6)
    _, quat = store.values("/sessions/s1/achieved", "Transform3D:quaternion", "tick")
    np.testing.assert_allclose(quat[:, 0], cat(flushes, "achieved_quat")[rows], atol=1e-6)
    at, _ = store.values("/sessions/s1/target", "Transform3D:translation", "tick")
    assert at == [t for t in drawn.tolist() if t >= 5]
    # The tip trail: one strip per drawn tick, ending at the tip, growing by one point each time.
    trail = store.rows("/sessions/s1/trail/achieved", "LineStrips3D:strips", "tick")
    assert [t for t, _ in trail] == drawn.tolist()
    assert [len(s[0]) for _, s in trail] == list(range(1, len(drawn) + 1))
    np.testing.assert_allclose(
        [s[0][-1] for _, s in trail], cat(flushes, "achieved_pos")[rows], atol=1e-6
    )


def test_joint_transforms_move_the_robot_to_the_tip(
    trace: dict[str, Any], panda: RobotModel
) -> None:
    store, flushes = trace["store"], trace["flushes"]
    q = cat(flushes, "q")
    tree = rru.UrdfTree.from_file_path(urdf_file_of(panda), frame_prefix="s1/")
    ticks = [t for t, _ in store.rows("/sessions/s1/joint_tf", "Transform3D:child_frame", "tick")]
    drawn = sorted(set(ticks))
    assert ticks == [t for t in drawn for _ in panda.joint_names]
    for tick in drawn[:3] + drawn[-2:]:
        values = q[tick - 1]
        # Each moving joint: the SDK's own URDF joint model at the value sent.
        rows = transforms(store, "/sessions/s1/joint_tf", "tick", tick)
        for j, (child, _, trans, quat) in enumerate(rows):
            joint = tree.get_joint_by_name(panda.joint_names[j])
            assert joint is not None and child == f"s1/{joint.child_link}"
            ref = joint.compute_transform(float(values[j]), clamp=False)
            ref_t = ref.translation.as_arrow_array().to_pylist()[0]
            ref_q = ref.quaternion.as_arrow_array().to_pylist()[0]
            np.testing.assert_allclose(trans, ref_t, atol=1e-6)
            assert same_rotation(np.asarray(quat), np.asarray(ref_q), 1e-6)
        # The chain composed: the tip where Pinocchio's FK puts it, i.e. on the tip axes.
        tip = link_pose(
            store, "sessions/s1", tick, "tick", f"s1/{panda.default_tip}", "s1/panda_link0"
        )
        fk = panda.fk(values)
        np.testing.assert_allclose(tip.translation, fk.translation, atol=1e-5)
        np.testing.assert_allclose(tip.rotation, fk.rotation, atol=1e-5)


def test_solves_hold_convergence_results_and_the_solution(
    trace: dict[str, Any], panda: RobotModel
) -> None:
    store, results, records = trace["store"], trace["results"], trace["records"]
    root = "/solves/panda"
    steps, perr = store.values(
        f"{root}/convergence/position_error", "Scalars:scalars", "solver_iteration"
    )
    assert steps == list(range(2 * len(records)))
    np.testing.assert_array_equal(perr[:, 0], [r.position_error for r in records] * 2)
    _, damping = store.values(f"{root}/convergence/damping", "Scalars:scalars", "solver_iteration")
    np.testing.assert_array_equal(damping[:, 0], [r.damping for r in records] * 2)
    req, status = store.values(f"{root}/result/status", "Scalars:scalars", "request")
    assert req == [0, 1] and status[:, 0].tolist() == [0.0, 2.0]
    _, ms = store.values(f"{root}/result/solve_time_ms", "Scalars:scalars", "request")
    np.testing.assert_allclose(ms[:, 0], [1e3 * r.elapsed_s for r in results])
    log = store.rows(f"{root}/result/log", "TextLog:text", "request")
    assert [v[0].split(":")[1].split()[0] for _, v in log] == ["solved", "timed_out"]
    for request, res in enumerate(results):
        tip = link_pose(
            store, "solves/panda", request, "request", f"solves/panda/{panda.default_tip}",
            "solves/panda/panda_link0",
        )  # fmt: skip
        fk = panda.fk(np.asarray(res.values))
        np.testing.assert_allclose(tip.translation, fk.translation, atol=1e-5)
        _, achieved = store.values(f"{root}/achieved", "Transform3D:translation", "request")
        np.testing.assert_allclose(achieved[request, 0], fk.translation, atol=1e-6)


def test_every_plot_of_the_blueprint_has_data(trace: dict[str, Any]) -> None:
    store = trace["store"]
    origins = []
    for chunk in store.blueprint:
        rb = chunk.to_record_batch()
        if "ViewBlueprint:space_origin" in rb.schema.names:
            kinds = rb.column("ViewBlueprint:class_identifier").to_pylist()
            for kind, origin in zip(
                kinds, rb.column("ViewBlueprint:space_origin").to_pylist(), strict=True
            ):
                if kind[0] in ("TimeSeries", "TextLog"):
                    origins.append(origin[0])
    assert len(origins) >= 14
    temporal = {e for e, chunks in store.chunks.items() if any(not c.is_static for c in chunks)}
    for origin in origins:
        assert any(e == origin or e.startswith(origin + "/") for e in temporal), origin


def view_names(store: Store) -> dict[str, list[str]]:
    """Blueprint view names -> their space origins."""
    out: dict[str, list[str]] = {}
    for chunk in store.blueprint:
        rb = chunk.to_record_batch()
        if "ViewBlueprint:display_name" in rb.schema.names:
            names = rb.column("ViewBlueprint:display_name").to_pylist()
            origins = rb.column("ViewBlueprint:space_origin").to_pylist()
            for name, origin in zip(names, origins, strict=True):
                if name:
                    out.setdefault(name[0], []).append(origin[0] if origin else "")
    return out


def test_target_and_tip_are_told_apart_and_joints_have_their_own_colours(
    trace: dict[str, Any], panda: RobotModel
) -> None:
    store = trace["store"]
    labels = {}
    for name in ("target", "achieved"):
        entity = f"/sessions/s1/{name}/label"
        ((_, text),) = store.rows(entity, "Points3D:labels")
        ((_, color),) = store.rows(entity, "Points3D:colors")
        labels[text[0]] = color[0]
    assert set(labels) == {"target", "tip"} and labels["target"] != labels["tip"]
    ((_, colors),) = store.rows("/sessions/s1/joints/q", "SeriesLines:colors")
    assert len(colors) == panda.nq == len(set(colors))  # one distinct colour per joint
    ((_, names),) = store.rows("/sessions/s1/error/position", "SeriesLines:names")
    assert names == ["position error [mm]"]
    ((_, names),) = store.rows("/sessions/s1/error/rotation", "SeriesLines:names")
    assert names == ["rotation error [deg]"]
    views = view_names(store)
    three_d = next(n for n in views if n.startswith("s1: robot"))
    assert "target (orange)" in three_d and "tip (blue)" in three_d


def test_errors_have_a_full_and_a_steady_state_view(trace: dict[str, Any]) -> None:
    views = view_names(trace["store"])
    for name, unit in (("position", "mm"), ("rotation", "deg")):
        origin = f"/sessions/s1/error/{name}"
        assert views[f"{name} error [{unit}]"] == [origin]
        assert views[f"{name} error [{unit}], steady state"] == [origin]


def test_steady_state_scale_and_camera_ignore_transients(panda: RobotModel) -> None:
    rec = rr.RecordingStream("ik-service-test", recording_id="steady")
    view = SessionView(rec, "s2", None, None, panda.joint_names)
    rng = np.random.default_rng(3)
    cols = session_columns(panda, 1, 400, None, rng)
    steady = np.full(400, 1.2e-4)  # 0.12 mm ...
    steady[[10, 11, 390]] = [6.7e-3, 5e-3, 8e-3]  # ... and the start and halt spikes
    view.send(dataclasses.replace(cols, pos_err=steady))
    lo, hi = view.steady_range("position")
    assert lo == 0.0 and 0.12 < hi < 1.0  # [mm]: the spikes (5 to 8 mm) do not set the scale
    assert view.steady_range("rotation") is not None
    # framed on the path: a small eight far from the base is not lost in the view
    path_lo, path_hi = np.array([0.5, -0.1, 0.35]), np.array([0.5, 0.1, 0.45])
    cam = blueprints.camera_for(0.85, path_lo, path_hi)
    wide = blueprints.camera_for(0.85)
    assert np.linalg.norm(cam.eye - cam.look_target) < np.linalg.norm(wide.eye - wide.look_target)
    assert np.all(cam.look_target >= np.minimum(path_lo, 0) - 1e-9)
    assert cam.look_target[0] > 0.2 and cam.look_target[2] > 0.2  # between base and path


def test_recordings_are_written_compacted(panda: RobotModel, tmp_path: Path) -> None:
    from ik_service.trace.recording import compact

    rng = np.random.default_rng(5)

    def write(path: Path) -> None:
        rec = rr.RecordingStream("ik-service-test", recording_id="compact")
        rec.set_sinks(rr.FileSink(path))
        view = SessionView(rec, "s3", None, None, panda.joint_names)
        for k in range(30):  # thirty small flushes: one chunk per entity each
            view.send(session_columns(panda, 1 + 5 * k, 5, None, rng))
        layout = blueprints.layout([blueprints.session_tab(view)], "tick")
        rec.send_blueprint(layout, make_active=True, make_default=True)
        rec.flush()
        rec.disconnect()

    def chunks(path: Path) -> int:
        return len(rr.chunk.RrdReader(path).stream().to_chunks())

    raw = tmp_path / "raw.rrd"
    write(raw)
    before = chunks(raw)
    assert compact(raw)
    after = chunks(raw)
    print(f"chunks: {before} written, {after} compacted")
    assert after < before / 3
    store = Store(raw)
    ticks, _ = store.values("/sessions/s3/error/position", "Scalars:scalars", "tick")
    assert len(ticks) == 150  # nothing lost
    assert "position error [mm], steady state" in view_names(store)  # the layout is kept
    assert not list(tmp_path.glob("*.compacting"))
