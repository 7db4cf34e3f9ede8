"""Forward-kinematics cost: ``RobotModel.fk`` and the service's fk handler, one and several threads.

Cases, per robot (its default tip; baxter: its right gripper):

- ``fk``: ``RobotModel.fk(values, tip)`` (Pinocchio ``forwardKinematics`` +
  ``updateFramePlacement`` on the model's ``pin.Data`` for the calling thread), each call timed;
- ``handler``: ``wire.handlers.fk(robot, request)``, what the service's fk callback does between
  decoding the request and encoding the reply (joint-name mapping, value checks, FK, the reply
  map), each call timed;
- ``fk x T threads``: ``T`` threads call ``fk`` on one shared model at once; the wall time of all
  calls divided by their number (the GIL serialises them: this measures what concurrency costs).

Inputs are random configurations within limits (numpy seed 0). Per-call times in microseconds:
median and p99 (``fk``, ``handler``), mean per call (threads). To compare two versions of the
package, run this file once per version in the same session, alternately (``PYTHONPATH`` pointing
at the other version's ``service/`` and ``clients/``; the first output line names the package
file that was imported)::

    python bench/fk_bench.py [--n 20000] [--threads 4] [--robots panda ur5 baxter] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import threading
import time
from datetime import UTC, datetime

import numpy as np

import ik_service
from ik_service.models import RobotModel, load_preset
from ik_service.wire import handlers

TIPS = {"baxter": "right_gripper"}


def timed(call, args: list) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Per-call wall times [us] of ``call(*a)`` for each ``a`` in ``args``."""
    out = np.empty(len(args))
    clock = time.perf_counter_ns
    for i, a in enumerate(args):
        t0 = clock()
        call(*a)
        out[i] = clock() - t0
    return out / 1e3


def threaded(robot: RobotModel, tip: str, configs: list[np.ndarray], threads: int) -> float:
    """Mean wall time per call [us] of ``threads`` threads calling ``fk`` at once."""
    start = threading.Barrier(threads + 1)

    def run(k: int) -> None:
        mine = configs[k::threads]
        start.wait()
        for q in mine:
            robot.fk(q, tip)

    pool = [threading.Thread(target=run, args=(k,)) for k in range(threads)]
    for t in pool:
        t.start()
    start.wait()
    t0 = time.perf_counter()
    for t in pool:
        t.join()
    return (time.perf_counter() - t0) / len(configs) * 1e6


def bench(name: str, n: int, threads: int) -> dict:
    robot = load_preset(name)
    tip = TIPS.get(name, robot.default_tip)
    rng = np.random.default_rng(0)
    configs = [robot.random_values(rng) for _ in range(n)]
    requests = [
        {"joints": {"name": robot.joint_names, "position": q.tolist()}, "tip": tip} for q in configs
    ]
    for q, r in zip(configs[:200], requests[:200], strict=True):  # warm-up
        robot.fk(q, tip)
        handlers.fk(robot, r)
    fk = timed(robot.fk, [(q, tip) for q in configs])
    handler = timed(handlers.fk, [(robot, r) for r in requests])
    many = threaded(robot, tip, configs, threads)
    return {
        "robot": name,
        "tip": tip,
        "n": n,
        "fk_median_us": float(np.median(fk)),
        "fk_p99_us": float(np.percentile(fk, 99)),
        "handler_median_us": float(np.median(handler)),
        "handler_p99_us": float(np.percentile(handler, 99)),
        "threads": threads,
        "threaded_mean_us": many,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--n", type=int, default=20000, help="calls per case and robot")
    ap.add_argument("--threads", type=int, default=4)
    ap.add_argument("--robots", nargs="*", default=["panda", "ur5", "baxter"])
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args()
    print(f"package: {ik_service.__file__}")
    rows = [bench(name, args.n, args.threads) for name in args.robots]
    print(
        f"{'robot':8s} {'fk p50':>8s} {'fk p99':>8s} {'handler p50':>12s} {'handler p99':>12s} "
        f"{'fk x ' + str(args.threads) + ' threads':>16s}   [us per call]"
    )
    for r in rows:
        print(
            f"{r['robot']:8s} {r['fk_median_us']:8.2f} {r['fk_p99_us']:8.2f} "
            f"{r['handler_median_us']:12.2f} {r['handler_p99_us']:12.2f} "
            f"{r['threaded_mean_us']:16.2f}"
        )
    out = {
        "when": datetime.now(UTC).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "package": ik_service.__file__,
        "rows": rows,
    }
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
