import importlib.util
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench" / "ik_bench.py"


@pytest.fixture(scope="module")
def ik_bench():
    spec = importlib.util.spec_from_file_location("ik_bench", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_benchmark_script_runs_its_protocol(ik_bench):
    row = ik_bench.bench_robot("ur5", n=10, seed=0, rtb_tol=5e-11, with_rtb=False)
    assert row["robot"] == "ur5" and row["n"] == 10 and row["dof"] == 6
    ours = row["ours"]
    assert 0 <= ours["success_pct"] <= 100
    assert ours["median_ms"] <= ours["p95_ms"] <= ours["p99_ms"] <= ours["max_ms"]


def test_benchmark_success_check_rejects_wrong_and_out_of_limit_answers(ik_bench):
    from ik_service.models import load_preset

    robot = load_preset("panda")
    q = robot.mid_values()
    target = robot.fk(q)
    assert ik_bench.check(robot, q, target)[0]
    off = q.copy()
    off[0] += 1e-3
    assert not ik_bench.check(robot, off, target)[0]
    out = q.copy()
    out[3] = robot.upper[3] + 1e-6
    assert not ik_bench.check(robot, out, robot.fk(out))[0]
