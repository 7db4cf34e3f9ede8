"""Scenes over the wire: ``<prefix>/<model>/svc/scene`` (add, remove, list, clear), on disk.

Each model has one scene (:class:`ik_service.collision.Scene`) held by the service process. A
collision-free solve carries the scene it was asked under to the worker
(:func:`attach`, read back by :func:`scene_of_request`), so workers hold no scene state and
a solve always sees the scene as it was when its query arrived.

With a data directory the scenes live in ``DIR/scenes/<model>.json``
(``{"format": 1, "model", "version", "obstacles"}``), written atomically (temporary file, fsync,
rename, directory fsync) on every change and read at start; an unreadable file is skipped with a
log line. A scene outlives its model's unregistration (a re-registered model finds it again).
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ik_service.collision import (
    CollisionChecker,
    RobotGeometry,
    Scene,
    geometry_for,
    obstacle_of,
)
from ik_service.errors import IKError, InvalidOptions, ModelNotFound
from ik_service.models import Registry, RobotModel
from ik_service.wire import codec
from ik_service.wire.store import write_atomic

if TYPE_CHECKING:  # the worker processes read scenes (scene_of_request) without zenoh
    import zenoh

log = logging.getLogger("ik_service.wire.scenes")

FORMAT = 1
_FILE = re.compile(r"^([a-z0-9_-]{1,64})\.json$")
SCENE_FIELD = "_scene"
"""The request field that carries a collision-free solve's scene to the worker (never sent by
clients: the request schema has no such field)."""


class Scenes:
    """The scenes of one instance (thread-safe).

    Args:
        registry: the service's models (a scene request for an unknown model is refused).
        directory: the data directory, or None to keep scenes in memory only.
    """

    def __init__(
        self,
        registry: Registry,
        directory: str | Path | None,
        urdf_of: Callable[[str], str | None] = lambda model: None,
    ) -> None:
        self.registry = registry
        self.folder = None if directory is None else Path(directory).expanduser() / "scenes"
        self.urdf_of = urdf_of
        """A registered model's URDF text (None for a preset): its collision geometry."""
        self._scenes: dict[str, Scene] = {}
        self._geometries: dict[str, tuple[RobotModel, RobotGeometry]] = {}
        self._lock = threading.Lock()

    def checker(self, model: str) -> CollisionChecker:
        """A new collision checker of the model and its scene as it is now (one per caller).

        Raises:
            ModelNotFound: unknown model.
            InvalidModel: its collision geometry cannot be built.
        """
        robot = self.registry.get(model)
        held = self._geometries.get(model)
        if held is None or held[0] is not robot:  # built once per model object
            held = (robot, geometry_for(robot, self.urdf_of(model)))
            self._geometries[model] = held
        return CollisionChecker(held[1], self.get(model))

    def open(self) -> None:
        """Read the stored scenes (creates the folder)."""
        if self.folder is None:
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        for path in sorted(self.folder.iterdir()):
            m = _FILE.match(path.name)
            if m is None:
                if path.name.endswith(".tmp"):
                    with contextlib.suppress(OSError):
                        path.unlink()
                continue
            try:
                data = json.loads(path.read_text("ascii"))
                if data.get("format") != FORMAT or data.get("model") != m.group(1):
                    raise ValueError(f"format {data.get('format')!r}, model {data.get('model')!r}")
                scene = Scene.from_wire(data["obstacles"], int(data["version"]))
            except (OSError, ValueError, KeyError, TypeError, IKError) as exc:
                log.warning("skipping scene file %s: %s", path.name, exc)
                continue
            self._scenes[m.group(1)] = scene

    def get(self, model: str) -> Scene:
        """The model's scene (empty if it has none)."""
        with self._lock:
            return self._scenes.get(model, Scene())

    def apply(self, model: str, request: dict[str, Any]) -> Scene:
        """Apply a checked scene request; the scene after it.

        Raises:
            ModelNotFound: unknown model.
            InvalidOptions, TooLarge: a bad obstacle, an unknown name, too many obstacles.
        """
        if model not in self.registry:
            raise ModelNotFound(model, self.registry.ids())
        op = request["op"]
        with self._lock:
            scene = self._scenes.get(model, Scene())
            if op == "list":
                return scene
            if op == "add":
                items = request.get("obstacles") or []
                if not items:
                    raise InvalidOptions("op 'add' needs 'obstacles': a list of obstacles")
                obstacles = [obstacle_of(o, f"obstacles[{i}]") for i, o in enumerate(items)]
                new = scene.add(obstacles)
            elif op == "remove":
                names = request.get("names") or []
                if not names:
                    raise InvalidOptions("op 'remove' needs 'names': the obstacles to remove")
                new = scene.remove(names)
            else:
                new = scene.clear()
            self._write(model, new)
            self._scenes[model] = new
            return new

    def on_scene(self, query: zenoh.Query, model: str, key: Any) -> None:
        """Answer one scene query (the zenoh callback of ``<prefix>/<model>/svc/scene``)."""
        from ik_service.wire import queries  # zenoh: the service process only

        request = queries.request(query, "scene_request", 1 << 20)
        if request is None:
            return
        rid = request.get("request_id")
        try:
            scene = self.apply(model, request)
        except IKError as exc:
            queries.reply(query, codec.error_body(rid, exc), key)
            return
        out = codec.body(rid, model=model, version=scene.version, obstacles=scene.to_wire())
        queries.reply(query, out, key)

    def _write(self, model: str, scene: Scene) -> None:
        if self.folder is None:
            return
        doc = {"format": FORMAT, "model": model, "version": scene.version,
               "obstacles": scene.to_wire()}  # fmt: skip
        data = json.dumps(doc, ensure_ascii=True, indent=1).encode("ascii")
        write_atomic(self.folder, model, data)


def attach(request: dict[str, Any], scene: Scene) -> dict[str, Any]:
    """A collision-free solve request with its scene (for the worker)."""
    return {**request, SCENE_FIELD: {"version": scene.version, "obstacles": scene.to_wire()}}


def scene_of_request(request: dict[str, Any]) -> Scene:
    """The scene a request carries (:func:`attach`; the empty scene if none)."""
    raw = request.get(SCENE_FIELD)
    if not raw:
        return Scene()
    return Scene.from_wire(raw["obstacles"], int(raw["version"]))


__all__ = ["SCENE_FIELD", "Scenes", "attach", "scene_of_request"]
