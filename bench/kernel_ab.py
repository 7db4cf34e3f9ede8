"""A/B of the compiled solver kernel: an older kernel.py against the current one, same targets.

Both kernels are loaded in one process and called alternately on the same targets (the order
flips every target), so they see the same machine load; the ratio of medians is what to quote.
The older file is a copy of ``service/ik_service/solver/kernel.py`` from another commit (it must
be self-contained, as it was before the shared ``numerics`` package)::

    git show <commit>:service/ik_service/solver/kernel.py > /tmp/oldk/old_kernel.py
    python bench/kernel_ab.py --old /tmp/oldk panda ur5 xarm7 so101
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from ik_service.models import load_preset
from ik_service.solver import kernel as new
from ik_service.solver.lm import LM_RECORD
from ik_service.solver.types import SolveOptions


def run(old, name: str, n: int = 3000, seed: int = 0) -> dict:
    robot = load_preset(name)
    c = robot.chain()
    lim = np.ascontiguousarray(np.column_stack([c.lower, c.upper, c.wrap.astype(float)]))
    rng = np.random.default_rng(seed)
    opts = SolveOptions()
    kp, kr = opts.kernel_params, opts.kernel_record
    op = np.array((kp.position_weight, kp.orientation_weight, kp.position_tolerance,
                   kp.rotation_tolerance, kp.lm_lambda, kp.rho_min, kp.alpha,
                   float(kp.max_iterations), 0.0, 0.0, 0.0))  # fmt: skip
    mid = robot.mid_values()[c.index]
    trace = np.empty((0, 4))
    args = (c.placement, c.axis, c.kind, c.tip_placement, lim)
    t_old, t_new = [], []
    for i in range(n + 50):
        target = np.asarray(robot.fk(robot.random_values(rng)).homogeneous[:3], order="C")
        starts = mid[None, :].copy()
        out, stats = np.empty(mid.size), np.zeros(8)
        for which in (0, 1) if i % 2 else (1, 0):
            t0 = time.perf_counter_ns()
            if which == 0:
                old.solve_chain(*args, target, op, starts, mid, 20, 0, math.inf, out, stats, trace)
            else:
                new.solve_chain(*args, target, kr, LM_RECORD, starts, mid, 20, 0, math.inf, out,
                                trace, 0, 0)  # fmt: skip
            dt = time.perf_counter_ns() - t0
            if i >= 50:
                (t_old if which == 0 else t_new).append(dt)
    o, w = float(np.median(t_old)) / 1e3, float(np.median(t_new)) / 1e3
    return {"robot": name, "n": n, "old_median_us": o, "new_median_us": w, "ratio": w / o}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--old", required=True, help="folder holding old_kernel.py")
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("robots", nargs="*", default=["panda", "ur5", "xarm7", "so101"])
    args = ap.parse_args()
    sys.path.insert(0, args.old)
    import old_kernel  # type: ignore[import-not-found]

    rows = [run(old_kernel, name, args.n) for name in args.robots]
    print(f"{'robot':8s} {'old median':>11s} {'new median':>11s} {'new/old':>8s}   [us]")
    for r in rows:
        print(f"{r['robot']:8s} {r['old_median_us']:11.2f} {r['new_median_us']:11.2f} "
              f"{r['ratio']:8.3f}")  # fmt: skip
    import json

    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
