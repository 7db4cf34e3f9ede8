"""The Levenberg-Marquardt damping schedule, shared by the compiled kernel and the Pinocchio path.

Damping ``rho = lambda E + rho_min`` with ``E = e^T W e / 2`` (Sugihara 2011). A step that lowers
``E`` is taken and ``lambda`` shrinks (``lambda * lambda_down``, at least ``lambda_floor``); a step
that does not is rejected and ``lambda`` grows (``lambda * lambda_up + lambda_bump``). An attempt
gives up after ``max_stalls`` steps in a row that were rejected or kept ``E`` above
``stall_ratio`` of its previous value, or once ``lambda`` exceeds ``lambda_max``.
"""

from __future__ import annotations

from typing import NamedTuple

from ik_service.numerics.records import record


class LMSchedule(NamedTuple):
    """The constants of the damping schedule (see the module docstring)."""

    stall_ratio: float = 0.999
    max_stalls: int = 8
    lambda_down: float = 0.5
    lambda_floor: float = 1e-12
    lambda_up: float = 8.0
    lambda_bump: float = 1e-6
    lambda_max: float = 1e8


LM = LMSchedule()
"""The schedule every solve uses."""

LM_RECORD = record(LM)
""":data:`LM` as the record the compiled kernel takes."""
