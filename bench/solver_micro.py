"""The solver alone, measured tightly: ``IKSolver.solve`` per target, minimum of repeats.

For each robot: N FK targets of random configurations within limits, solved from the mid-limit
seed with the default options; each target's time is the minimum over R repeats (which removes
most of a shared machine's noise), and the table gives the median and mean over targets [us].
Meant for before/after comparisons of the solver's code path, run alternately.

    python bench/solver_micro.py [--n 1000] [--repeats 5] [--robots ur5 so101 xarm7 panda]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from ik_service.models import Registry
from ik_service.solver.solver import IKSolver


def measure(name: str, n: int, repeats: int, seed: int) -> dict[str, float]:
    robot = Registry.with_presets([name]).get(name)
    solver = IKSolver(robot)
    solver.warm_up()
    lo = np.where(np.isfinite(robot.lower), robot.lower, -np.pi)
    hi = np.where(np.isfinite(robot.upper), robot.upper, np.pi)
    qs = np.random.default_rng(seed).uniform(lo, hi, size=(n, len(lo)))
    targets = [robot.fk(q) for q in qs]
    start = robot.mid_values()
    best = np.full(n, np.inf)
    for _ in range(repeats):
        for i, target in enumerate(targets):
            t0 = time.perf_counter()
            solver.solve(target, seed=start)
            best[i] = min(best[i], time.perf_counter() - t0)
    return {"median_us": float(np.median(best) * 1e6), "mean_us": float(np.mean(best) * 1e6)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--n", type=int, default=1000, help="targets per robot (default 1000)")
    ap.add_argument("--repeats", type=int, default=5, help="repeats per target (default 5)")
    ap.add_argument("--robots", nargs="+", default=["ur5", "so101", "xarm7", "panda"])
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    rows = {r: measure(r, args.n, args.repeats, args.seed) for r in args.robots}
    print(f"{'robot':14s} {'median us':>10s} {'mean us':>10s}")
    for name, row in rows.items():
        print(f"{name:14s} {row['median_us']:10.2f} {row['mean_us']:10.2f}")
    print(json.dumps({"n": args.n, "repeats": args.repeats, "results": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
