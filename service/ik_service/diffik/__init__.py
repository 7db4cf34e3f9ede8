"""Differential IK: one tick (pure), the session state machine, the tick scheduler."""

from ik_service.diffik.params import SessionParams
from ik_service.diffik.scheduler import Scheduler
from ik_service.diffik.session import Session, State
from ik_service.diffik.tick import DiffIK, StepInfo

__all__ = ["DiffIK", "Scheduler", "Session", "SessionParams", "State", "StepInfo"]
