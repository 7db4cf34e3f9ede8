"""IK solver benchmark, TRAC-IK's protocol, side by side with roboticstoolbox-python's ik_LM.

For each robot: N random joint configurations within limits, FK (Pinocchio) gives the target,
the seed is the mid-limit nominal pose, a solve succeeds only when every component of the
world-frame position error and rotation error (Log(R_d R^T)) is within 1e-5, the solution is
within limits, and it took at most the 5 ms budget. The same targets go to ``ETS.ik_LM`` (C++
Levenberg-Marquardt of roboticstoolbox-python, an optional benchmark-only dependency), built from
the same kinematic chain, one target after the other in the same loop so both see the same
machine load.

    python bench/ik_bench.py --n 2000 [--robots panda ur5 ...] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from datetime import UTC, datetime

import numpy as np
import pinocchio as pin

from ik_service.models import Chain, RobotModel, load_preset
from ik_service.solver.solver import IKSolver
from ik_service.solver.types import SolveOptions

ROBOTS = ["panda", "ur5", "ur10_limited", "xarm7", "z1", "so101"]
TOL = 1e-5
BUDGET_S = 5e-3


def rtb_ets(chain: Chain):  # type: ignore[no-untyped-def]
    """The same chain as a roboticstoolbox ETS (axes must be +-x, +-y or +-z)."""
    import roboticstoolbox as rtb

    ets = []
    for k in range(len(chain.index)):
        ets.append(rtb.ET.SE3(chain.placement[k]))
        a = chain.axis[k]
        i = int(np.argmax(np.abs(a)))
        if abs(abs(a[i]) - 1.0) > 1e-9:
            raise ValueError(f"joint {k} has an unaligned axis {a}")
        flip = bool(a[i] < 0)
        qlim = [chain.lower[k], chain.upper[k]]
        if chain.kind[k] == 1:
            maker = (rtb.ET.tx, rtb.ET.ty, rtb.ET.tz)[i]
        else:
            maker = (rtb.ET.Rx, rtb.ET.Ry, rtb.ET.Rz)[i]
        ets.append(maker(jindex=k, flip=flip, qlim=qlim))
    ets.append(rtb.ET.SE3(chain.tip_placement))
    return rtb.ETS(ets)


def check(robot: RobotModel, values: np.ndarray, target: pin.SE3) -> tuple[bool, float, float]:
    """TRAC-IK success test with Pinocchio: every error component within TOL, within limits."""
    pose = robot.fk(values)
    e_p = target.translation - pose.translation
    e_r = pin.log3(target.rotation @ pose.rotation.T)
    ok = bool(np.all(np.abs(e_p) <= TOL) and np.all(np.abs(e_r) <= TOL))
    ok = ok and bool(np.all(values >= robot.lower) and np.all(values <= robot.upper))
    return ok, float(np.linalg.norm(e_p)), float(np.linalg.norm(e_r))


def stats(times: list[float], ok: list[bool]) -> dict[str, float]:
    t = np.array(times) * 1e3
    return {
        "success_pct": 100.0 * float(np.mean(ok)),
        "mean_ms": float(t.mean()),
        "median_ms": float(np.median(t)),
        "p95_ms": float(np.percentile(t, 95)),
        "p99_ms": float(np.percentile(t, 99)),
        "max_ms": float(t.max()),
    }


def bench_robot(name: str, n: int, seed: int, rtb_tol: float, with_rtb: bool) -> dict:
    robot = load_preset(name)
    chain = robot.chain()
    solver = IKSolver(robot)
    solver.warm_up([robot.default_tip])
    rng = np.random.default_rng(seed)
    configs = [robot.random_values(rng) for _ in range(n)]
    targets = [robot.fk(q) for q in configs]
    q_mid = robot.mid_values()
    ets = None
    if with_rtb:
        ets = rtb_ets(chain)
        for q in configs[:20]:  # same kinematics?
            diff = np.abs(ets.eval(q[chain.index]) - robot.fk(q).homogeneous).max()
            if diff > 1e-9:
                raise RuntimeError(f"{name}: rtb FK differs from Pinocchio by {diff}")
        for T in targets[:20]:  # warm up
            ets.ik_LM(T.homogeneous, q0=q_mid[chain.index], tol=rtb_tol)
    options = [SolveOptions(rng_seed=i) for i in range(n)]
    ours_t, ours_ok, rtb_t, rtb_ok = [], [], [], []
    iters, restarts = [], []
    for i, T in enumerate(targets):
        t0 = time.perf_counter()
        res = solver.solve(T, seed=q_mid, options=options[i])
        dt = time.perf_counter() - t0
        ok, _, _ = check(robot, res.values, T)
        ours_t.append(dt)
        ours_ok.append(ok and res.success and dt <= BUDGET_S)
        iters.append(res.iterations)
        restarts.append(res.restarts)
        if ets is not None:
            Tep = T.homogeneous
            t0 = time.perf_counter()
            sol = ets.ik_LM(Tep, q0=q_mid[chain.index], ilimit=30, slimit=100, tol=rtb_tol)
            dt = time.perf_counter() - t0
            q = q_mid.copy()
            q[chain.index] = sol[0]
            ok, _, _ = check(robot, q, T)
            rtb_t.append(dt)
            rtb_ok.append(ok and dt <= BUDGET_S)
    out = {
        "robot": name,
        "dof": len(chain.index),
        "n": n,
        "ours": stats(ours_t, ours_ok)
        | {"median_iterations": float(np.median(iters)), "mean_restarts": float(np.mean(restarts))},
    }
    if ets is not None:
        out["rtb_ik_LM"] = stats(rtb_t, rtb_ok)
        out["ratio_median"] = out["ours"]["median_ms"] / out["rtb_ik_LM"]["median_ms"]
        out["ratio_mean"] = out["ours"]["mean_ms"] / out["rtb_ik_LM"]["mean_ms"]
    return out


def rtb_wanted(no_rtb: bool) -> bool:
    """True unless ``--no-rtb`` was given or roboticstoolbox-python is not installed (said)."""
    if no_rtb:
        return False
    try:
        import roboticstoolbox  # noqa: F401
    except ImportError:
        print("roboticstoolbox-python not installed: pip install -e '.[bench]'", file=sys.stderr)
        return False
    return True


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=2000, help="targets per robot")
    ap.add_argument("--robots", nargs="+", default=ROBOTS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rtb-tol", type=float, default=5e-11, help="ik_LM tolerance on E = e'We/2")
    ap.add_argument("--no-rtb", action="store_true", help="skip roboticstoolbox-python")
    ap.add_argument("--json", help="write the results to this file")
    args = ap.parse_args()
    with_rtb = rtb_wanted(args.no_rtb)
    rows = [bench_robot(r, args.n, args.seed, args.rtb_tol, with_rtb) for r in args.robots]
    hdr = f"{'robot':<13}{'solver':<10}{'success%':>9}{'mean':>8}{'median':>8}{'p95':>8}{'p99':>8}"
    print(hdr + "  (ms)")
    for r in rows:
        for key, label in (("ours", "ours"), ("rtb_ik_LM", "ik_LM")):
            if key in r:
                s = r[key]
                print(
                    f"{r['robot']:<13}{label:<10}{s['success_pct']:>9.2f}{s['mean_ms']:>8.3f}"
                    f"{s['median_ms']:>8.3f}{s['p95_ms']:>8.3f}{s['p99_ms']:>8.3f}"
                )
        if "ratio_median" in r:
            print(
                f"{'':<13}{'ratio':<10}{'':>9}{r['ratio_mean']:>8.2f}{r['ratio_median']:>8.2f}"
                "   (ours / ik_LM)"
            )
    doc = {
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "command": " ".join(sys.argv),
        "machine": platform.platform(),
        "protocol": "TRAC-IK: mid-limit seed, |e_i| <= 1e-5 per component, within limits, 5 ms",
        "results": rows,
    }
    text = json.dumps(doc, indent=2)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
