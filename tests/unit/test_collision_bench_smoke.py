"""bench/collision_bench.py runs its protocol (a few targets, no roboticstoolbox)."""

import importlib.util
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[2] / "bench"


def test_collision_benchmark_runs_and_verifies() -> None:
    sys.path.insert(0, str(BENCH))
    try:
        spec = importlib.util.spec_from_file_location(
            "collision_bench", BENCH / "collision_bench.py"
        )
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(BENCH))
    row = module.bench_robot("ur5", n=3, seed=0, with_rtb=False)
    assert row["n"] == 3 and row["active_pairs"] > 0
    for key in ("reject", "repair"):
        assert row[key]["failed_independent_check"] == 0
        assert row[key]["median_ms"] <= row[key]["max_ms"]
