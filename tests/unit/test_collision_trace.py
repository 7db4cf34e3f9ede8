"""The scene and the closest-pair distance in a written ``.rrd``, read back (real Rerun files)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ik_service.collision import Scene
from ik_service.models import load_preset
from ik_service.trace import blueprints
from ik_service.trace.recording import Recording
from ik_service.trace.scene import log_scene
from ik_service.trace.views import SessionView

from .test_trace_rrd import N, Store, session_columns

OBSTACLES = [
    {"name": "table", "shape": "box", "size": [1.6, 1.6, 0.05],
     "pose": {"position": [0, 0, -0.045], "orientation": [0, 0, 0, 1]}},
    {"name": "ball", "shape": "sphere", "size": [0.1],
     "pose": {"position": [0.5, 0, 0.5], "orientation": [0, 0, 0, 1]}},
    {"name": "post", "shape": "cylinder", "size": [0.05, 0.8],
     "pose": {"position": [0.5, 0.4, 0.4], "orientation": [0, 0, 0, 1]}},
    {"name": "bar", "shape": "capsule", "size": [0.03, 0.4],
     "pose": {"position": [0.0, -0.5, 0.5], "orientation": [0.7071068, 0, 0, 0.7071068]}},
    {"name": "floor", "shape": "plane", "size": [],
     "pose": {"position": [0, 0, -0.2], "orientation": [0, 0, 0, 1]}},
]  # fmt: skip


def test_scene_and_min_distance_read_back(tmp_path: Path) -> None:
    robot = load_preset("panda")
    path = tmp_path / "scene.rrd"
    rec = Recording("ik-service-test", "scene", file=path)
    view = SessionView(rec.rec, "s1", robot, None, robot.joint_names, robot_rate_hz=50.0)
    wire = Scene.from_wire(OBSTACLES).to_wire()
    assert log_scene(rec.rec, view.root, view.robot.root_frame, wire) == len(OBSTACLES)
    cols = session_columns(robot, 1, N, None, np.random.default_rng(0))
    cols.min_distance = np.linspace(0.2, 0.01, len(cols))
    view.send(cols)
    rec.send_blueprint(blueprints.layout([blueprints.session_tab(view)], "tick"))
    rec.close()
    store = Store(path)
    for o, component in zip(
        OBSTACLES,
        ["Boxes3D:half_sizes", "Ellipsoids3D:half_sizes", "Cylinders3D:lengths",
         "Capsules3D:lengths", "Boxes3D:half_sizes"],
        strict=True,
    ):  # fmt: skip
        rows = store.rows(f"/sessions/s1/scene/{o['name']}", component)
        assert len(rows) == 1, (o["name"], list(store.chunks))
    half = np.array(store.rows("/sessions/s1/scene/table", "Boxes3D:half_sizes")[0][1])
    assert np.allclose(half, [[0.8, 0.8, 0.025]])
    _, d = store.values("/sessions/s1/collision/min_distance", "Scalars:scalars", "tick")
    assert np.allclose(d.ravel(), cols.min_distance)
