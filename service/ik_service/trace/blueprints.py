"""The default layout of a trace in the viewer: a tab per session and per solved model.

A session's tab: the 3D view (robot, target and tip axes, labelled, their trails), the
position and rotation error in mm and degrees, each twice (the whole run, and a steady-state view
whose scale the start and halt transients do not set), timing and condition-number plots, the
reference joints and their velocities (one colour per joint) and the state log. A model's solves
tab: the robot at the solution, the convergence traces per iteration, the per-request results.
The 3D camera frames the arm and the session's path (:func:`camera_for`).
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


VIEW_DIRECTION = np.array([0.75, -0.55, 0.37]) / np.linalg.norm([0.75, -0.55, 0.37])
"""From the look target towards the eye: in front of the arm, to its right, from above."""


def camera_for(
    reach: float, path_lo: np.ndarray | None = None, path_hi: np.ndarray | None = None
) -> Camera:
    """A camera that frames an arm of this reach [m] standing at the origin, z up.

    With the box ``[path_lo, path_hi]`` [m] of the path (targets and tip), it frames the box and
    the arm's lower body instead: it looks at the middle between the path and a point at a
    third of the reach above the base, from ``1.6 x`` the size of what it frames (at least
    0.25 m), so a path a few centimetres wide is not lost in a view sized for the whole reach.
    """
    reach = max(reach, 0.2)
    if path_lo is None or path_hi is None:
        look = np.array([0.2 * reach, 0.0, 0.3 * reach])
        return Camera(look, look + 1.3 * reach * VIEW_DIRECTION)
    base = np.array([0.0, 0.0, reach / 3])
    lo, hi = np.minimum(path_lo, base), np.maximum(path_hi, base)
    look = 0.5 * (0.5 * (path_lo + path_hi) + base)
    size = max(float(np.linalg.norm(hi - lo)), 0.25)
    return Camera(look, look + 1.6 * size * VIEW_DIRECTION)


def _eye_controls(
    reach: float | None, lo: np.ndarray | None = None, hi: np.ndarray | None = None
) -> rrb.EyeControls3D | None:
    if reach is None:
        return None
    cam = camera_for(reach, lo, hi)
    return rrb.EyeControls3D(position=cam.eye.tolist(), look_target=cam.look_target.tolist())


LEGEND = rrb.PlotLegend(corner=rrb.Corner2D.LeftTop)
"""Legends in the top left corner, where the plots start from rest (errors and joints start at
their first value, not at an extreme)."""


def error_views(view: SessionView, name: str, unit: str) -> rrb.Container:
    """The whole run and the steady state of ``error/<name>`` side by side."""
    origin = f"/{view.root}/error/{name}"
    steady = view.steady_range(name)
    axis = rrb.ScalarAxis(range=steady, zoom_lock=False) if steady is not None else None
    return rrb.Horizontal(
        rrb.TimeSeriesView(name=f"{name} error [{unit}]", origin=origin, plot_legend=LEGEND),
        rrb.TimeSeriesView(name=f"{name} error [{unit}], steady state", origin=origin,
                           axis_y=axis, plot_legend=rrb.PlotLegend(visible=False)),
        name=f"{name} error",
    )  # fmt: skip


def session_tab(view: SessionView) -> rrb.Container:
    """Return a session's tab: the 3D view, the error and timing plots, the joints."""
    root = f"/{view.root}"
    contents = [f"+ {root}/**", *[f"- {p}" for p in view.robot.hidden]]
    return rrb.Horizontal(
        rrb.Spatial3DView(
            name=f"{view.session}: robot, target (orange) and tip (blue), trails: last "
            f"{TRAIL_S:g} s",
            origin="/",
            contents=contents,
            eye_controls=_eye_controls(view.reach, view.path_lo, view.path_hi),
        ),
        rrb.Vertical(
            error_views(view, "position", "mm"),
            error_views(view, "rotation", "deg"),
            rrb.TimeSeriesView(name="lateness, target age [s]", origin=f"{root}/timing",
                               plot_legend=LEGEND),
            rrb.TimeSeriesView(name="Jacobian condition number", origin=f"{root}/cond",
                               plot_legend=rrb.PlotLegend(visible=False)),
        ),
        rrb.Vertical(
            rrb.TimeSeriesView(name="reference joints", origin=f"{root}/joints/q",
                               plot_legend=LEGEND),
            rrb.TimeSeriesView(name="joint velocities", origin=f"{root}/joints/dq",
                               plot_legend=LEGEND),
            rrb.TextLogView(name="state", origin=f"{root}/state"),
            row_shares=[2, 2, 1],
        ),
        column_shares=[2, 1.6, 1.2],
        name=f"session {view.session}",
    )  # fmt: skip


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
