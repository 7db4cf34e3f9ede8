"""docs/scaling.md's Ray recipe: its core runs here; the Ray part only when ``ray`` is installed."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ik_service.models import Registry
from ik_service.solver import pose_to_lists

DOC = Path(__file__).resolve().parents[2] / "docs" / "scaling.md"


def recipe(name: str) -> str:
    text = DOC.read_text()
    start = text.index(f"```python\n# recipe: {name}\n") + len("```python\n")
    return text[start : text.index("```", start)]


def targets(n: int) -> np.ndarray:
    robot = Registry.with_presets(["panda"]).get("panda")
    rng = np.random.default_rng(1)
    rows = []
    for _ in range(n):
        p, q = pose_to_lists(robot.fk(robot.random_values(rng)))
        rows.append([*p, *q])
    return np.asarray(rows)


def test_the_recipe_core_solves_chunks_in_order() -> None:
    ns: dict[str, Any] = {}
    exec(compile(recipe("core"), str(DOC), "exec"), ns)
    solver = ns["ChunkSolver"]("panda")
    rows = targets(5)
    out = solver.solve_chunk(rows, timeout_ms=60_000.0)  # bounded by max_restarts
    robot = Registry.with_presets(["panda"]).get("panda")
    assert [ok for ok, _ in out] == [True] * 5
    for (_, q), row in zip(out, rows, strict=True):
        p, _ = pose_to_lists(robot.fk(np.asarray(q)))
        assert np.allclose(p, row[:3], atol=1e-4)


def test_the_ray_recipe_runs_when_ray_is_installed() -> None:
    pytest.importorskip("ray")
    ns: dict[str, Any] = {"targets": targets(40)}
    exec(compile(recipe("core") + recipe("ray"), str(DOC), "exec"), ns)
    try:
        assert len(ns["results"]) == 40 and all(ok for ok, _ in ns["results"])
    finally:
        ns["ray"].shutdown()
