"""Task solves and stacked session tasks: several tips, free yaw, posture (in-process).

1. Two tips: baxter, N random configurations, both grippers' FK poses as one two-tip solve from
   the mid-limit seed (5 ms budget, tolerances 1e-5): success and time.
2. Free yaw: panda, N FK targets turned by a random angle about the tool's z axis, solved with
   ``rz`` free (5 ms): success and time, beside the plain solve of the unturned targets.
3. Posture: panda, N/3 FK targets and as many random rest postures; the joint distance of the
   solution to the posture [rad], plain task solve against one with the posture (weight 0.05),
   and with the posture in distance mode (5 ms spent, the solution nearest the posture): medians.
4. Session posture: a panda session core tracks a closed tip path (period 8 s, 0.15 m, 0.4 rad)
   for 60 s of simulated time at 100 Hz from the rest posture; the elbow's (``panda_link4``)
   distance from its rest position at each period start (pure null-space motion), without and
   with the posture task (gain 1/s), for the DLS and the QP step.

    python bench/tasks_bench.py [--n 300]
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import pinocchio as pin

from ik_service.diffik import DiffIK, SessionParams
from ik_service.diffik.tasks import SessionTasks
from ik_service.diffik.tick import warmup
from ik_service.models import load_preset
from ik_service.solver.solver import IKSolver
from ik_service.solver.tasks import AxisBounds, FrameTask, Posture
from ik_service.solver.types import SolveOptions

REST = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
BUDGET = SolveOptions(timeout_ms=5.0, rng_seed=0)


def timed(fn):  # type: ignore[no-untyped-def]
    t0 = time.perf_counter()
    out = fn()
    return out, (time.perf_counter() - t0) * 1e3


def two_tips(n: int) -> dict[str, float]:
    robot = load_preset("baxter")
    solver = IKSolver(robot)
    solver.warm_up()
    rng = np.random.default_rng(1)
    ok, ms = 0, []
    for _ in range(n):
        q = robot.random_values(rng)
        tasks = [FrameTask(t, robot.fk(q, t)) for t in ("left_gripper", "right_gripper")]
        res, t = timed(lambda tasks=tasks: solver.solve_tasks(tasks, options=BUDGET))
        ok += res.success
        ms.append(t)
    return {
        "success_pct": 100 * ok / n,
        "median_ms": float(np.median(ms)),
        "p95_ms": float(np.percentile(ms, 95)),
    }


def free_yaw(n: int) -> dict[str, float]:
    robot = load_preset("panda")
    solver = IKSolver(robot)
    solver.warm_up()
    rng = np.random.default_rng(2)
    free = AxisBounds.of(free=["rz"])
    ok = ok_plain = 0
    ms, ms_plain = [], []
    for _ in range(n):
        target = robot.fk(robot.random_values(rng))
        turned = target * pin.SE3(
            pin.rpy.rpyToMatrix(0, 0, rng.uniform(-math.pi, math.pi)), np.zeros(3)
        )
        task = [FrameTask(robot.default_tip, turned)]
        res, t = timed(lambda task=task: solver.solve_tasks(task, options=BUDGET, bounds=free))
        plain, tp = timed(lambda target=target: solver.solve(target, options=BUDGET))
        ok += res.success
        ok_plain += plain.success
        ms.append(t)
        ms_plain.append(tp)
    return {
        "success_pct": 100 * ok / n,
        "median_ms": float(np.median(ms)),
        "plain_success_pct": 100 * ok_plain / n,
        "plain_median_ms": float(np.median(ms_plain)),
    }


def posture(n: int) -> dict[str, float]:
    robot = load_preset("panda")
    solver = IKSolver(robot)
    solver.warm_up()
    rng = np.random.default_rng(3)
    d_plain, d_post, d_spent, ms_post = [], [], [], []
    ok = 0
    for i in range(n):
        target = robot.fk(robot.random_values(rng))
        rest = robot.random_values(rng)
        opts = SolveOptions(timeout_ms=50.0, max_restarts=30, rng_seed=i)
        task = [FrameTask(robot.default_tip, target)]
        plain = solver.solve_tasks(task, options=opts)
        pulled, t = timed(
            lambda task=task, opts=opts, rest=rest: solver.solve_tasks(
                task, options=opts, posture=Posture(rest, 0.05)
            )
        )
        spent = solver.solve_tasks(
            task, options=SolveOptions(timeout_ms=5.0, mode="distance", rng_seed=i),
            posture=Posture(rest, 0.05),
        )  # fmt: skip
        if plain.success and pulled.success and spent.success:
            ok += 1
            d_plain.append(float(np.linalg.norm(plain.values - rest)))
            d_post.append(float(np.linalg.norm(pulled.values - rest)))
            d_spent.append(float(np.linalg.norm(spent.values - rest)))
            ms_post.append(t)
    return {
        "all_solved_pct": 100 * ok / n,
        "distance_plain_median_rad": float(np.median(d_plain)),
        "distance_posture_median_rad": float(np.median(d_post)),
        "distance_posture_distance_mode_5ms_median_rad": float(np.median(d_spent)),
        "posture_median_ms": float(np.median(ms_post)),
    }


def session_drift(solver: str, with_posture: bool) -> list[float]:
    robot = load_preset("panda")
    elbow_id = robot.model.getFrameId("panda_link4")

    def elbow(q: np.ndarray) -> np.ndarray:
        data = robot.thread_data()
        pin.framesForwardKinematics(robot.model, data, robot.to_q(q))
        return data.oMf[elbow_id].translation.copy()

    rate = 100.0
    core = DiffIK(robot, SessionParams(rate_hz=rate, solver=solver), REST)
    core.set_tasks(SessionTasks(posture=REST, posture_gain=1.0) if with_posture else None)
    home, e0 = robot.fk(REST), elbow(REST)
    period, amp, dt = 8.0, 0.15, 1.0 / rate
    w, per = 2 * math.pi / period, round(period * rate)
    drift = []
    for k in range(round(60.0 * rate) + 1):
        if k % per == 0:
            drift.append(float(np.linalg.norm(elbow(core.q) - e0)))
        t = k * dt
        dp = amp * np.array(
            [0.5 * (1 - math.cos(w * t)), math.sin(w * t), 0.5 * math.sin(2 * w * t)]
        )
        R = pin.exp3(np.array([0.4 * math.sin(w * t), 0.4 * (1 - math.cos(w * t)), 0.0]))
        core.track(pin.SE3(R @ home.rotation, home.translation + dp), None, dt)
    return drift


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--n", type=int, default=300, help="targets per solver case (default 300)")
    args = ap.parse_args()
    warmup()
    out = {
        "two_tips_baxter": two_tips(args.n),
        "free_yaw_panda": free_yaw(args.n),
        "posture_panda": posture(args.n // 3),
        "session_elbow_drift_m": {
            f"{s} {'posture' if p else 'none'}": session_drift(s, p)
            for s in ("dls", "qp")
            for p in (False, True)
        },
    }
    for name in ("two_tips_baxter", "free_yaw_panda", "posture_panda"):
        print(f"{name:18s} " + "  ".join(f"{k} {v:.3f}" for k, v in out[name].items()))
    print("session elbow drift at each 8 s period start over 60 s [m]:")
    for name, d in out["session_elbow_drift_m"].items():
        print(f"  {name:12s} " + " ".join(f"{x:.3f}" for x in d))
    print(json.dumps({"n": args.n, **out}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
