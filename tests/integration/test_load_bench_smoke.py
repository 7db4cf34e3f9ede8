"""A short run of ``bench/load_bench.py``: the script works and nothing is lost or doubled."""

from __future__ import annotations

import json
import subprocess

import pytest
from conftest import PY, ROOT

pytestmark = pytest.mark.integration


def test_load_bench_short_run_matches_every_query_to_one_reply() -> None:
    out = subprocess.run(
        [PY, "bench/load_bench.py", "--clients", "2", "--duration", "1.5", "--warmup", "0.5",
         "--workers", "1"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode in (0, 1), out.stderr[-3000:]  # 1: a check failed (speed, on this box)
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["ok"]["nothing_lost_or_doubled"], report
    assert "phase" in out.stdout and "RSS service+workers" in out.stdout
    for phase in ("singles", "singles+batches"):
        s = report[phase]["singles"]
        assert s["sent"] == s["replied"] > 0 and report[phase]["latency_ms"]["p50"] > 0
    b = report["singles+batches"]["batch_client"]
    assert b["sent"] == b["replied"] >= 1
    assert report["singles+batches"]["batches"][0]["results"] == 10_000  # the widest batch
    assert report["rss_mb"]["start"] > 0 and report["worker_restarts"] == 0
