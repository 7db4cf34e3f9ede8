"""The model registry: presets from example-robot-data and models registered from URDF text."""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator

import pinocchio as pin

from ik_service.errors import InvalidModel, ModelExists, ModelNotFound
from ik_service.models.catalogue import urdf_path
from ik_service.models.presets import PRESETS
from ik_service.models.reduce import movable_joints
from ik_service.models.robot import RobotModel
from ik_service.models.urdf import MAX_URDF_BYTES, UrdfLimits, build_model
from ik_service.models.values import DEFAULT_MEASURED_TOLERANCE

MODEL_ID = re.compile(r"^[a-z0-9_-]{1,64}$")
"""Valid model ids (they appear in zenoh key expressions)."""


def load_preset(name: str, measured_tolerance: float = DEFAULT_MEASURED_TOLERANCE) -> RobotModel:
    """Build one preset model (``measured_tolerance``: see :class:`RobotModel`).

    Raises:
        ModelNotFound: if there is no such preset.

    """
    preset = PRESETS.get(name)
    if preset is None:
        raise ModelNotFound(name, PRESETS)
    path = urdf_path(preset.urdf)
    full = pin.buildModelFromUrdf(str(path))
    return RobotModel.from_pinocchio(
        name,
        full,
        tips=preset.tips,
        keep=preset.chain,
        source=f"example-robot-data:{preset.urdf}",
        description=preset.description,
        acceleration=dict(zip(preset.chain, preset.acceleration, strict=True))
        if preset.acceleration
        else None,
        measured_tolerance=measured_tolerance,
    )


def model_from_urdf(
    model_id: str,
    urdf: str,
    tip: str,
    lock: Iterable[str] = (),
    *,
    tips: Iterable[str] = (),
    max_bytes: int = MAX_URDF_BYTES,
    limits: UrdfLimits | None = None,
    description: str = "",
    unlock: Iterable[str] = (),
    source: str = "urdf",
    measured_tolerance: float = DEFAULT_MEASURED_TOLERANCE,
) -> RobotModel:
    """Build a model from URDF text (parsed safely; meshes are never read).

    Only the joints on the root-to-tip chains of the tips move; every other joint is locked at
    its neutral value (clamped into its limits). ``unlock`` keeps more joints movable, ``lock``
    locks joints on a chain too (:func:`ik_service.models.reduce.movable_joints`).

    Args:
        model_id: the new model's id (``[a-z0-9_-]{1,64}``).
        urdf: URDF document text.
        tip: default tip frame.
        lock: joints to lock at their neutral value (clamped into limits), on a chain or not.
        tips: further tip frames to advertise.
        unlock: joints off the tips' chains to keep movable.
        max_bytes: size limit of the text (when ``limits`` is not given).
        limits: structural bounds checked before the model is built (default: ``UrdfLimits``
            with ``max_bytes``).
        description: one line for listings.
        source: where the text came from (for descriptions: ``urdf``, ``file:<path>``).
        measured_tolerance: see :class:`RobotModel` [rad] or [m].

    Raises:
        InvalidModel, TooLarge, JointNotFound, FrameNotFound: see the model builders; also
            InvalidModel when a tip's pose is not finite (:meth:`RobotModel.check_kinematics`).

    """
    check_model_id(model_id)
    lock = list(lock)
    full, _ = build_model(urdf, limits or UrdfLimits(max_bytes=max_bytes), lock)
    all_tips = [tip, *[t for t in tips if t != tip]]
    keep = movable_joints(full, all_tips, lock, list(unlock))
    robot = RobotModel.from_pinocchio(
        model_id,
        full,
        tips=all_tips,
        keep=keep,
        source=source,
        description=description,
        measured_tolerance=measured_tolerance,
        urdf=urdf,
    )
    robot.check_kinematics()
    return robot


def check_model_id(model_id: str) -> str:
    """Return the id if it is valid for a key expression.

    Raises:
        InvalidModel: otherwise.

    """
    if not isinstance(model_id, str) or not MODEL_ID.match(model_id):
        raise InvalidModel(f"model id {model_id!r} must match {MODEL_ID.pattern}")
    return model_id


class Registry:
    """Models by id. Not thread-safe: each worker process holds its own."""

    def __init__(self, models: Iterable[RobotModel] = ()) -> None:
        self._models: dict[str, RobotModel] = {}
        for m in models:
            self.add(m)

    @classmethod
    def with_presets(
        cls,
        names: Iterable[str] | None = None,
        measured_tolerance: float = DEFAULT_MEASURED_TOLERANCE,
    ) -> Registry:
        """A registry holding the given presets (all of them by default)."""
        return cls(
            load_preset(n, measured_tolerance) for n in (PRESETS if names is None else names)
        )

    def add(self, model: RobotModel, *, replace: bool = False) -> RobotModel:
        """Add a model.

        Raises:
            ModelExists: if the id is taken and ``replace`` is false.

        """
        check_model_id(model.id)
        if model.id in self._models and not replace:
            raise ModelExists(model.id)
        self._models[model.id] = model
        return model

    def register_urdf(
        self, model_id: str, urdf: str, tip: str, lock: Iterable[str] = ()
    ) -> RobotModel:
        """Build a model from URDF text and add it (see :func:`model_from_urdf`)."""
        if model_id in self._models:
            raise ModelExists(model_id)
        return self.add(model_from_urdf(model_id, urdf, tip, lock))

    def remove(self, model_id: str) -> RobotModel:
        """Remove a model and return it.

        Raises:
            ModelNotFound: if there is none.

        """
        try:
            return self._models.pop(model_id)
        except (KeyError, TypeError):
            raise ModelNotFound(str(model_id), self._models) from None

    def get(self, model_id: str) -> RobotModel:
        """The model with that id.

        Raises:
            ModelNotFound: if there is none.

        """
        try:
            return self._models[model_id]
        except (KeyError, TypeError):
            raise ModelNotFound(str(model_id), self._models) from None

    def ids(self) -> list[str]:
        """Ids of the models held, sorted."""
        return sorted(self._models)

    def __contains__(self, model_id: object) -> bool:
        return model_id in self._models

    def __iter__(self) -> Iterator[RobotModel]:
        return iter(self._models.values())

    def __len__(self) -> int:
        return len(self._models)


__all__ = ["MODEL_ID", "Registry", "check_model_id", "load_preset", "model_from_urdf"]
