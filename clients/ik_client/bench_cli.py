"""``ik bench MODEL``: end-to-end latency of single solves to random reachable targets.

The targets are the FK poses (``fk`` queries) of uniformly random joint values within the
model's limits (``[-pi, pi]`` where a joint is unbounded), drawn from ``--rng-seed``; each is then
solved alone from the mid-range seed, and the latency [ms] is measured around each query. The
progress bar (tqdm) is shown only when stderr is a terminal and ``--json`` is not given.
"""

from __future__ import annotations

import argparse
import math
import random
import time
from typing import Any

from ik_client import cliutil
from ik_client.cliutil import print_json, table


def add_bench_parser(sub: Any) -> argparse.ArgumentParser:
    """Add ``ik bench`` to the ``ik`` parser's subparsers (the caller adds the common flags)."""
    s = sub.add_parser(
        "bench",
        help="latency benchmark: single solves to random reachable targets",
        description=__doc__.split("\n\n", 1)[0] if __doc__ else None,
    )
    s.add_argument("model", help="model id")
    s.add_argument("--n", type=cliutil.positive_int, default=200, help="number of solves")
    s.add_argument("--tip", help="tip frame (default: the model's default tip)")
    s.add_argument(
        "--timeout-ms", type=cliutil.positive_float,
        help="solver time budget per solve [ms] (service default 5)",
    )  # fmt: skip
    s.add_argument("--rng-seed", type=int, default=0, help="seed of the random targets")
    s.set_defaults(func=cmd_bench)
    return s


def _pct(values: list[float], p: float) -> float:
    """The ``p``-th percentile of sorted ``values`` (nearest rank)."""
    return values[min(len(values) - 1, int(p / 100 * len(values)))]


def cmd_bench(ik: Any, args: argparse.Namespace) -> int:
    """Run ``ik bench``; prints a table (or JSON) of latency and solver-time percentiles."""
    info = ik.describe(args.model, timeout=args.timeout)
    rng = random.Random(args.rng_seed)

    def bound(x: float, default: float) -> float:
        return x if math.isfinite(x) else default

    targets = []
    for _ in range(args.n):
        q = [rng.uniform(bound(j.lower, -math.pi), bound(j.upper, math.pi)) for j in info.joints]
        targets.append(ik.fk(args.model, q, tip=args.tip).pose)
    lat: list[float] = []
    solve_us: list[float] = []
    ok = 0
    with cliutil.progress(args.n, enabled=not args.json) as bar:
        for pose in targets:
            t0 = time.perf_counter()
            r = ik.solve(args.model, pose, tip=args.tip, timeout_ms=args.timeout_ms)
            lat.append((time.perf_counter() - t0) * 1e3)
            solve_us.append(r.solve_us)
            ok += r.success
            bar.update(1)
    lat.sort()
    solve_us.sort()
    out = {
        "model": args.model,
        "n": args.n,
        "success_rate": ok / args.n,
        "latency_ms": {
            "p50": _pct(lat, 50),
            "p95": _pct(lat, 95),
            "p99": _pct(lat, 99),
            "max": lat[-1],
        },
        "solve_ms": {f"p{p}": _pct(solve_us, p) / 1e3 for p in (50, 95, 99)},
    }
    if args.json:
        print_json(out)
        return cliutil.OK
    rows = [
        ["end-to-end [ms]", *(f"{out['latency_ms'][k]:.3f}" for k in ("p50", "p95", "p99"))],
        ["solver [ms]", *(f"{out['solve_ms'][k]:.3f}" for k in ("p50", "p95", "p99"))],
    ]
    print(f"{args.model}: {args.n} solves, success {100 * out['success_rate']:.1f}%")
    print(table(rows, ["", "p50", "p95", "p99"]))
    return cliutil.OK


__all__ = ["add_bench_parser", "cmd_bench"]
