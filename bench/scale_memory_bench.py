"""Memory and start-up of one ``ik-service``: RSS and PSS of every process.

Starts ``ik-service`` with every preset (or ``--models``) and ``--workers N``, waits for its
``ready`` line, and reads ``/proc/PID/smaps_rollup`` of the service process, the workers'
fork server and each worker
(PSS splits shared pages fairly between the processes mapping them). Then one solve per model
through ``IKClient`` (so lazily loaded models are loaded where they are used), and measures
again. Start-up is from the process launch to its ``ready`` line (and the service's own
``startup_s``, which starts after its imports), median of ``--starts`` runs (the first run warms
the kernel cache and is not counted).

    python bench/scale_memory_bench.py [--workers 2] [--models a,b] [--starts 3] [--json-out F]

Prints a table, then one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from e2e_bench import free_port

ROOT = Path(__file__).resolve().parents[1]


def rollup(pid: int) -> dict[str, float]:
    """RSS and PSS [MB] of a process (``/proc/PID/smaps_rollup``)."""
    out: dict[str, float] = {}
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
        name, _, rest = line.partition(":")
        if name in ("Rss", "Pss", "Pss_Anon", "Pss_File", "Shared_Clean", "Private_Dirty"):
            out[name.lower()] = round(int(rest.split()[0]) / 1024.0, 1)
    return out


def start(models: str | None, workers: int, tmp: Path, n: int) -> tuple[Any, str, Path]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    log = tmp / f"svc{n}.log"
    args = [sys.executable, "-m", "ik_service.wire.main", "--listen", ep, "--workers",
            str(workers), "--no-data-dir"]  # fmt: skip
    if models:
        args += ["--models", models]
    proc = subprocess.Popen(args, cwd=ROOT, stderr=log.open("wb"), stdout=subprocess.DEVNULL)
    proc.launched = time.monotonic()  # type: ignore[attr-defined]
    return proc, ep, log


def wait_ready(proc: Any, log: Path, timeout: float = 300.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"ik-service exited: {log.read_text()[-2000:]}")
        recs = {}
        for line in log.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue
            recs[r.get("msg")] = r
        if "ready" in recs:
            wall = time.monotonic() - proc.launched
            return {"startup_s": recs["ready"]["startup_s"], "wall_s": round(wall, 3),
                    **recs["service up"]}  # fmt: skip
        time.sleep(0.02)
    raise RuntimeError("ik-service not ready")


def stop(proc: Any) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


def children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def snapshot(pid: int, workers: list[int]) -> dict[str, Any]:
    """Service, fork server (the service's other children) and workers."""
    others = [c for c in children(pid) if c not in workers]
    return {"service": rollup(pid), "forkserver": [rollup(c) for c in others],
            "workers": [rollup(w) for w in workers]}  # fmt: skip


def total_pss(snap: dict[str, Any]) -> float:
    procs = [snap["service"], *snap["forkserver"], *snap["workers"]]
    return round(sum(p["pss"] for p in procs), 1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", help="comma separated preset ids (default: every preset)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--starts", type=int, default=3, help="timed starts after a first one")
    ap.add_argument("--json-out")
    args = ap.parse_args()
    from ik_client import IKClient

    tmp = Path(tempfile.mkdtemp(prefix="ik-mem-"))
    startups, walls = [], []
    for n in range(args.starts + 1):
        proc, ep, log = start(args.models, args.workers, tmp, n)
        up = wait_ready(proc, log)
        if n:
            startups.append(up["startup_s"])
            walls.append(up["wall_s"])
        if n < args.starts:
            stop(proc)
    before = snapshot(proc.pid, up["worker_pids"])
    with IKClient(ep, timeout=30.0) as ik:
        infos = ik.models()
        for m in infos:
            # one hard target per model: the fast path cannot answer it, a worker does
            for _ in range(2 * args.workers):
                ik.solve(m.model, [9.0, 0.0, 0.0], [0, 0, 0, 1], timeout_ms=20, rng_seed=1)
    after = snapshot(proc.pid, up["worker_pids"])
    stop(proc)
    out = {
        "load": os.getloadavg()[0],
        "models": [m.model for m in infos],
        "workers": args.workers,
        "startup_s_median": round(statistics.median(startups), 3),
        "startup_s": startups,
        "launch_to_ready_s_median": round(statistics.median(walls), 3),
        "launch_to_ready_s": walls,
        "ready": before,
        "after_one_solve_per_model": after,
    }
    print(f"{len(infos)} models, {args.workers} workers, load {out['load']:.2f}")
    print(
        f"ready (median of {len(startups)}): {out['launch_to_ready_s_median']:.2f} s from the "
        f"process launch, startup_s {out['startup_s_median']:.2f} s (after the imports)"
    )
    print(f"{'process':<22}{'RSS ready':>11}{'PSS ready':>11}{'RSS used':>11}{'PSS used':>11}")
    rows = [("service", before["service"], after["service"])]
    rows += [(f"fork server {i}", b, a) for i, (b, a) in
             enumerate(zip(before["forkserver"], after["forkserver"], strict=False))]  # fmt: skip
    rows += [(f"worker {i}", b, a) for i, (b, a) in
             enumerate(zip(before["workers"], after["workers"], strict=True))]  # fmt: skip
    for name, b, a in rows:
        print(f"{name:<22}{b['rss']:>11.1f}{b['pss']:>11.1f}{a['rss']:>11.1f}{a['pss']:>11.1f}")
    out["total_pss_ready"], out["total_pss_used"] = total_pss(before), total_pss(after)
    print(
        f"{'all processes (PSS)':<22}{'':>11}{out['total_pss_ready']:>11.1f}{'':>11}"
        f"{out['total_pss_used']:>11.1f}"
    )
    print(json.dumps(out))
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
