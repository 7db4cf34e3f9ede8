"""Solve, check with FK, and solve a batch with the ik_client library.

python clients/examples/solve_with_client.py [--connect tcp/127.0.0.1:7447]
"""

import argparse
import math

from ik_client import IKClient

parser = argparse.ArgumentParser()
parser.add_argument("--connect", default="tcp/127.0.0.1:7447")
args = parser.parse_args()

with IKClient(args.connect) as ik:
    print("models:", ", ".join(m.model for m in ik.models()))
    r = ik.solve("panda", [0.4, 0.1, 0.5], [1, 0, 0, 0])
    print(
        f"{r.status}: {r.position_residual:.1e} m, {r.iterations} iterations, {r.solve_us:.0f} us"
    )
    pose = ik.fk("panda", r.solution).pose
    print("fk check:", [round(x, 4) for x in pose.position])
    circle = [
        ([0.45 + 0.1 * math.cos(a), 0.1 * math.sin(a), 0.4], [1, 0, 0, 0])
        for a in (2 * math.pi * k / 12 for k in range(12))
    ]
    results = ik.solve_batch("panda", circle, seed=r.solution)
    print(f"batch: {sum(x.success for x in results)}/{len(results)} solved, in request order")
