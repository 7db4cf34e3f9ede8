"""The default layout of a trace in the viewer: a tab per session and per solved model.

A session's tab: the 3D view (robot, target and tip axes, their trails), the error, timing and
condition-number plots, the reference joints, their velocities and the state log. A model's
solves tab: the robot at the solution, the convergence traces per iteration, the per-request
results. The 3D camera is placed from the arm's reach (:func:`camera_for`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import rerun.blueprint as rrb

from ik_service.trace.views import TRAIL_S, SessionView, SolveView


class Camera(NamedTuple):
    """A 3D camera: the point it looks at and where it is, both [m] in the robot's root frame."""

    look_target: np.ndarray
    eye: np.ndarray


def camera_for(reach: float) -> Camera:
    """A camera that frames an arm of this reach [m] standing at the origin, z up."""
    reach = max(reach, 0.2)
    look = np.array([0.2 * reach, 0.0, 0.3 * reach])
    return Camera(look, look + 1.3 * reach * np.array([0.75, -0.55, 0.37]))


def _eye_controls(reach: float | None) -> rrb.EyeControls3D | None:
    if reach is None:
        return None
    cam = camera_for(reach)
    return rrb.EyeControls3D(position=cam.eye.tolist(), look_target=cam.look_target.tolist())


def session_tab(view: SessionView) -> rrb.Container:
    """Return a session's tab: the 3D view, the error and timing plots, the joints."""
    root = f"/{view.root}"
    contents = [f"+ {root}/**", *[f"- {p}" for p in view.robot.hidden]]
    return rrb.Horizontal(
        rrb.Spatial3DView(
            name=f"{view.session}: robot, target and tip (trails: last {TRAIL_S:g} s)",
            origin="/",
            contents=contents,
            eye_controls=_eye_controls(view.reach),
        ),
        rrb.Vertical(
            rrb.TimeSeriesView(name="position error [m]", origin=f"{root}/error/position"),
            rrb.TimeSeriesView(name="rotation error [rad]", origin=f"{root}/error/rotation"),
            rrb.TimeSeriesView(name="lateness, target age [s]", origin=f"{root}/timing"),
            rrb.TimeSeriesView(name="Jacobian condition number", origin=f"{root}/cond"),
        ),
        rrb.Vertical(
            rrb.TimeSeriesView(name="reference joints", origin=f"{root}/joints/q"),
            rrb.TimeSeriesView(name="joint velocities", origin=f"{root}/joints/dq"),
            rrb.TextLogView(name="state", origin=f"{root}/state"),
            row_shares=[2, 2, 1],
        ),
        column_shares=[2, 1.2, 1.2],
        name=f"session {view.session}",
    )


def solve_tab(view: SolveView) -> rrb.Container:
    """Return a model's solves tab: 3D at the solution, convergence, per-request results."""
    root = f"/{view.root}"
    contents = [
        f"+ {root}/robot/**",
        f"+ {root}/target",
        f"+ {root}/achieved",
        f"+ {root}/joint_tf/**",
        f"+ {root}/tf_static",
        *[f"- {p}" for p in view.robot.hidden],
    ]
    return rrb.Horizontal(
        rrb.Spatial3DView(
            name=f"{view.model}: solution, target and tip",
            origin="/",
            contents=contents,
            eye_controls=_eye_controls(view.reach),
        ),
        rrb.Vertical(
            rrb.TimeSeriesView(
                name="convergence: position error [m]",
                origin=f"{root}/convergence/position_error",
            ),
            rrb.TimeSeriesView(
                name="convergence: rotation error [rad]",
                origin=f"{root}/convergence/rotation_error",
            ),
            rrb.TimeSeriesView(
                name="damping, attempt",
                origin=f"{root}/convergence",
                contents=[f"+ {root}/convergence/damping", f"+ {root}/convergence/attempt"],
            ),
        ),
        rrb.Vertical(
            rrb.TimeSeriesView(name="solve time [ms]", origin=f"{root}/result/solve_time_ms"),
            rrb.TimeSeriesView(
                name="iterations, restarts, status",
                origin=f"{root}/result",
                contents=[
                    f"+ {root}/result/iterations",
                    f"+ {root}/result/restarts",
                    f"+ {root}/result/status",
                ],
            ),
            rrb.TimeSeriesView(
                name="residuals [m, rad]",
                origin=f"{root}/result",
                contents=[
                    f"+ {root}/result/position_residual",
                    f"+ {root}/result/rotation_residual",
                ],
            ),
            rrb.TextLogView(name="results", origin=f"{root}/result/log"),
        ),
        column_shares=[2, 1.5, 1.2],
        name=f"solves {view.model}",
    )


def layout(tabs: Sequence[rrb.Container], timeline: str) -> rrb.Blueprint:
    """Return the default layout: the tabs (one alone fills the window), ``timeline`` shown."""
    return rrb.Blueprint(
        rrb.Tabs(*tabs) if len(tabs) != 1 else tabs[0],
        rrb.TimePanel(timeline=timeline),
        rrb.SelectionPanel(state="collapsed"),
        collapse_panels=False,
    )
