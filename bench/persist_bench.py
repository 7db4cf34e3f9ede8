"""Start-up cost of stored and shared registered models (real ik-service processes on loopback).

1. A service with an empty data dir registers N arms (6 revolute joints, distinct link lengths):
   latency of each registration (structure checks, capped child build, in-process build, record
   fsynced, workers and fast path warmed).
2. It is killed (SIGKILL) and restarted on the same data dir: start-up time with N stored models
   (records prove their child build: no child at start) against a start with none.
3. A second instance with an empty data dir joins: time it takes the N models from the first
   (each through the capped child build).

Prints a table and a JSON line. ``python bench/persist_bench.py --n 20``
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "clients"))

from ik_client import IKClient  # noqa: E402


def arm(k: int) -> str:
    links = "".join(f'<link name="l{i}"/>' for i in range(7))
    joints = "".join(
        f'<joint name="j{i}" type="revolute"><parent link="l{i}"/><child link="l{i + 1}"/>'
        f'<origin xyz="0 0 {0.1 + 0.001 * k + 0.01 * i:.4f}"/>'
        f'<axis xyz="{"0 0 1" if i % 2 else "0 1 0"}"/>'
        '<limit lower="-3" upper="3" effort="1" velocity="2"/></joint>'
        for i in range(6)
    )
    return f'<robot name="a{k}">{links}{joints}</robot>'


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Svc:
    def __init__(self, data: Path, log: Path, *extra: str) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.log = log
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "ik_service.wire.main", "--listen", self.endpoint,
             "--models", "panda", "--workers", "1", "--data-dir", str(data), *extra],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=open(log, "wb"),
        )  # fmt: skip

    def records(self) -> list[dict[str, Any]]:
        out = []
        for line in self.log.read_text(errors="replace").splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                pass
        return out

    def ready(self, timeout: float = 600.0) -> float:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(self.log.read_text())
            for r in self.records():
                if r.get("msg") == "ready":
                    return float(r["startup_s"])
            time.sleep(0.05)
        raise RuntimeError("not ready")

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            self.proc.wait(60)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--n", type=int, default=20, help="registered models")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="persist-bench-"))
    out: dict[str, Any] = {"n": args.n, "load": os.getloadavg()[0]}
    empty = Svc(tmp / "empty", tmp / "empty.log")
    out["startup_empty_s"] = empty.ready()
    empty.stop()
    a = Svc(tmp / "a", tmp / "a.log", "--max-models", str(args.n + 2))
    a.ready()
    reg_ms = []
    with IKClient(a.endpoint, timeout=60) as ik:
        for k in range(args.n):
            t = time.perf_counter()
            ik.register(f"arm{k}", arm(k), "l6")
            reg_ms.append((time.perf_counter() - t) * 1e3)
    out["register_ms"] = {"p50": statistics.median(reg_ms), "max": max(reg_ms)}
    a.stop(signal.SIGKILL)
    a = Svc(tmp / "a", tmp / "a2.log", "--max-models", str(args.n + 2))
    out["startup_stored_s"] = a.ready()
    (read,) = [r for r in a.records() if r.get("msg") == "data dir read"]
    out["data_dir_read_s"] = read["seconds"]
    out["loaded"] = len(read["loaded"])
    b = Svc(tmp / "b", tmp / "b.log", "--max-models", str(args.n + 2), "--connect", a.endpoint)
    out["startup_joiner_s"] = b.ready()
    (sync,) = [r for r in b.records() if r.get("msg") == "models taken from other instances"]
    out["sync_s"] = sync["seconds"]
    out["synced"] = len(sync["changed"])
    b.stop()
    a.stop()
    rows = [
        ("registration latency p50 / max [ms]", f"{out['register_ms']['p50']:.0f} / "
         f"{out['register_ms']['max']:.0f}"),
        ("start-up, empty data dir [s]", f"{out['startup_empty_s']:.2f}"),
        (f"start-up, {out['loaded']} stored models [s]", f"{out['startup_stored_s']:.2f}"),
        ("  of which building them (in-process, no child) [s]", f"{out['data_dir_read_s']:.2f}"),
        (f"start-up of a joiner taking {out['synced']} models [s]",
         f"{out['startup_joiner_s']:.2f}"),
        ("  of which taking them (child builds) [s]", f"{out['sync_s']:.2f}"),
    ]  # fmt: skip
    width = max(len(r[0]) for r in rows)
    for name, value in rows:
        print(f"{name.ljust(width)}  {value}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
