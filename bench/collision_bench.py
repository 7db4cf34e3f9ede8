"""Collision-free IK benchmark: a table under the arm, a shelf beside it, a 20 ms budget.

For each robot: N random joint configurations within limits that keep the margin on every active
pair (self and scene, checked on the full mesh geometry) give N reachable, collision-free target
poses (FK); the seed is the mid-limit pose. Three solvers, one target after the other in the same
loop (same machine load):

- ``reject``: ``collision.solve_clear``, the service's default: rejection with restarts;
- ``repair``: ``collision.solve_clear`` with a null-space repair of a colliding solution first
  (redundant arms only), then restarts;
- ``ik_LM``: roboticstoolbox-python's C++ ``ETS.ik_LM`` the MoveIt way: random restarts until the
  budget, each solution passed to the same collision check as a rejection callback (the service's
  :class:`CollisionChecker`, convex hulls).

Every solution is verified after the timed loop (a mesh check between two timed solves would
leave them with cold caches). A solve succeeds when it returns within the budget, every position
and rotation error component is within 1e-5, the values are within limits, and the *independent
check* passes: coal distances on the full geometry (the URDF's meshes as bounding-volume trees,
not the solver's convex hulls), every active pair at least the margin apart.

    python bench/collision_bench.py --n 200 [--robots panda ur5] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pinocchio as pin

sys.path.insert(0, str(Path(__file__).resolve().parent))

from ik_bench import check, rtb_ets, rtb_wanted
from ik_service.collision import CollisionChecker, Scene, for_preset
from ik_service.collision.geometry import PRESET_SRDF
from ik_service.collision.solve import solve_clear
from ik_service.models import RobotModel, load_preset
from ik_service.models.catalogue import robots_dir, urdf_path
from ik_service.models.presets import PRESETS
from ik_service.solver import IKSolver, SolveOptions

ROBOTS = ["panda", "ur5"]
BUDGET_MS = 20.0
MARGIN = 0.01
ALLOWED_S = BUDGET_MS * 1e-3 * 1.05
"""A result counts when it came within the budget plus 5 % (an attempt started before the budget
ends is finished), the same rule for every solver."""

SCENE = [
    {"name": "table", "shape": "box", "size": [1.6, 1.6, 0.05],
     "pose": {"position": [0.0, 0.0, -0.045], "orientation": [0, 0, 0, 1]}},
    {"name": "shelf", "shape": "box", "size": [0.5, 0.3, 0.03],
     "pose": {"position": [0.0, 0.55, 0.45], "orientation": [0, 0, 0, 1]}},
    {"name": "shelf_back", "shape": "box", "size": [0.5, 0.03, 0.9],
     "pose": {"position": [0.0, 0.72, 0.45], "orientation": [0, 0, 0, 1]}},
]  # fmt: skip
"""The table's top is 2 cm under the base (the base is fixed to the world and not checked)."""


class MeshCheck:
    """The independent check: coal distances on the URDF's meshes (BVH), same active pairs."""

    def __init__(self, robot: RobotModel, scene: Scene) -> None:
        import coal

        preset = PRESETS[robot.id]
        path = urdf_path(preset.urdf)
        full = pin.buildModelFromUrdf(str(path))
        share = str(robots_dir().parent.parent)
        geom = pin.buildGeomFromUrdf(
            full, str(path), pin.GeometryType.COLLISION, package_dirs=[share]
        )
        geom.addAllCollisionPairs()
        srdf = PRESET_SRDF.get(robot.id)
        if srdf is not None:
            pin.removeCollisionPairs(full, geom, str(robots_dir() / srdf))
        keep = set(robot.joint_names)
        lock = [j for j in range(1, full.njoints) if full.names[j] not in keep]
        q_ref = np.clip(pin.neutral(full), full.lowerPositionLimit, full.upperPositionLimit)
        model, rgeom = pin.buildReducedModel(full, geom, lock, q_ref)
        objs = rgeom.geometryObjects
        pairs = [(cp.first, cp.second) for cp in rgeom.collisionPairs]
        pairs = [(a, b) for a, b in pairs if objs[a].parentJoint != objs[b].parentJoint]
        n_robot = rgeom.ngeoms
        for o in scene.obstacles:
            from ik_service.collision.checker import obstacle_placement, obstacle_shape

            gid = rgeom.addGeometryObject(
                pin.GeometryObject(
                    "scene:" + o.name, 0, 0, obstacle_placement(o), obstacle_shape(o)
                )
            )
            pairs += [(i, gid) for i in range(n_robot) if objs[i].parentJoint != 0]
        self.model, self.geom, self.pairs = model, rgeom, pairs
        self.data, self.gdata = model.createData(), pin.GeometryData(rgeom)
        self.request = coal.DistanceRequest()
        self._coal = coal

    def min_distance(self, values: np.ndarray) -> float:
        """Smallest distance over the active pairs at ``values`` [m] (meshes, no hulls)."""
        pin.updateGeometryPlacements(self.model, self.data, self.geom, self.gdata, values)
        objs, oMg = self.geom.geometryObjects, self.gdata.oMg
        best = np.inf
        for a, b in self.pairs:
            res = self._coal.DistanceResult()
            d = self._coal.distance(
                objs[a].geometry, _tf(oMg[a]),
                objs[b].geometry, _tf(oMg[b]), self.request, res,
            )  # fmt: skip
            best = min(best, d)
        return float(best)


def _tf(M: pin.SE3):  # type: ignore[no-untyped-def]
    import coal

    return coal.Transform3s(M.rotation, M.translation)


def stats(times: list[float], ok: list[bool]) -> dict[str, float]:
    t = np.array(times) * 1e3
    return {
        "success_pct": 100.0 * float(np.mean(ok)),
        "median_ms": float(np.median(t)),
        "mean_ms": float(t.mean()),
        "p95_ms": float(np.percentile(t, 95)),
        "max_ms": float(t.max()),
    }


def targets_for(
    robot: RobotModel, mesh: MeshCheck, n: int, rng: np.random.Generator
) -> tuple[list[pin.SE3], int]:
    """N targets from configurations that keep the margin on the meshes; and the tries."""
    out: list[pin.SE3] = []
    tries = 0
    while len(out) < n:
        tries += 1
        q = robot.random_values(rng)
        if mesh.min_distance(q) >= MARGIN:
            out.append(robot.fk(q))
    return out, tries


def rtb_clear(
    ets,
    robot: RobotModel,
    checker: CollisionChecker,
    T: pin.SE3,
    q_mid: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray | None:  # type: ignore[no-untyped-def]
    """ik_LM with random restarts until the budget, rejecting solutions closer than the margin."""
    idx = robot.chain().index
    deadline = time.perf_counter() + BUDGET_MS * 1e-3
    q0 = q_mid[idx]
    while time.perf_counter() < deadline:
        sol = ets.ik_LM(T.homogeneous, q0=q0, ilimit=30, slimit=1, tol=5e-11)
        q = q_mid.copy()
        q[idx] = sol.q
        if sol.success and robot.within_limits(q) and checker.clear_of(q, MARGIN):
            return q
        q0 = robot.random_values(rng)[idx]
    return None


def bench_robot(name: str, n: int, seed: int, with_rtb: bool) -> dict:
    robot = load_preset(name)
    scene = Scene.from_wire(SCENE)
    checker = CollisionChecker(for_preset(robot), scene)
    mesh = MeshCheck(robot, scene)
    solver = IKSolver(robot)
    solver.warm_up([robot.default_tip])
    rng = np.random.default_rng(seed)
    targets, tries = targets_for(robot, mesh, n, rng)
    q_mid = robot.mid_values()
    ets = rtb_ets(robot.chain()) if with_rtb else None
    rows: dict[str, tuple[list[float], list[bool]]] = {k: ([], []) for k in ("repair", "reject")}
    if ets is not None:
        rows["ik_LM"] = ([], [])
    verified_fail = dict.fromkeys(rows, 0)
    late = dict.fromkeys(rows, 0)  # verified solutions returned after the budget (machine load)
    opts = [SolveOptions(timeout_ms=BUDGET_MS, rng_seed=i) for i in range(n)]
    found: list[tuple[str, int, float, np.ndarray | None]] = []  # verified after the loop
    for i, T in enumerate(targets):
        for strategy in ("repair", "reject") if i % 2 else ("reject", "repair"):
            t0 = time.perf_counter()
            res = solve_clear(solver, checker, T, q_mid, opts[i], None, MARGIN, strategy)
            dt = time.perf_counter() - t0
            found.append((strategy, i, dt, res.result.values if res.result.success else None))
        if ets is not None:
            t0 = time.perf_counter()
            q = rtb_clear(ets, robot, checker, T, q_mid, rng)
            found.append(("ik_LM", i, time.perf_counter() - t0, q))
    for key, i, dt, q in found:  # the independent check, kept out of the timed loop's caches
        ok = q is not None and check(robot, q, targets[i])[0]
        if ok and q is not None and mesh.min_distance(q) < MARGIN - 1e-6:
            verified_fail[key] += 1
            ok = False
        rows[key][0].append(dt)
        rows[key][1].append(ok and dt <= ALLOWED_S)
        late[key] += ok and dt > ALLOWED_S
    out: dict = {
        "robot": name,
        "n": n,
        "collision_free_config_fraction": n / tries,
        "active_pairs": checker.n_pairs,
    }
    for key, (t, ok) in rows.items():
        out[key] = stats(t, ok) | {
            "failed_independent_check": verified_fail[key],
            "verified_but_late": late[key],
        }
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=200, help="targets per robot")
    ap.add_argument("--robots", nargs="+", default=ROBOTS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-rtb", action="store_true", help="skip roboticstoolbox-python")
    ap.add_argument("--json", help="write the results to this file")
    args = ap.parse_args()
    with_rtb = rtb_wanted(args.no_rtb)
    rows = [bench_robot(r, args.n, args.seed, with_rtb) for r in args.robots]
    print(f"{'robot':<8}{'solver':<8}{'success%':>9}{'median':>8}{'mean':>8}{'p95':>8}{'max':>8}"
          "  (ms)  unverified  late")  # fmt: skip
    for r in rows:
        for key in ("repair", "reject", "ik_LM"):
            if key in r:
                s = r[key]
                print(
                    f"{r['robot']:<8}{key:<8}{s['success_pct']:>9.2f}{s['median_ms']:>8.3f}"
                    f"{s['mean_ms']:>8.3f}{s['p95_ms']:>8.3f}{s['max_ms']:>8.3f}"
                    f"  {s['failed_independent_check']:>10}  {s['verified_but_late']:>4}"
                )
    doc = {
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "command": " ".join(sys.argv),
        "machine": platform.platform(),
        "protocol": (
            f"collision-free random configs -> targets; mid-limit seed; |e_i| <= 1e-5; margin "
            f"{MARGIN} m on every active pair, verified on the meshes; {BUDGET_MS:g} ms budget"
        ),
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
