"""What an operator reads: the JSON log of a real ``ik-service`` process.

The service runs at debug level on the suite's warm numba cache (so it must not say that it
compiles the kernels) and serves a solve, a bad request and a session, whose request lines and
session open/close lines are read back. Whether a cache is cold is checked in subprocesses with
an empty and with the default cache (a real cold start compiles for minutes on a loaded machine:
its log line and duration are measured in bench/RESULTS.md, not here).
"""

from __future__ import annotations

import os
import subprocess

import msgpack
import pytest
import zenoh
from conftest import PY, ROOT, Service, poll, zconf

from ik_client import IKClient
from ik_client.session import open_session

pytestmark = pytest.mark.integration


def lines(svc: Service, logger: str) -> list[dict]:
    return [r for r in svc.records() if r.get("logger") == logger]


COLD = "from ik_service.wire.oplog import kernels_cold; print(kernels_cold())"


def test_a_cold_numba_cache_is_recognised(tmp_path):
    for env, expected in (({"NUMBA_CACHE_DIR": str(tmp_path)}, "True"), ({}, "False")):
        run = subprocess.run([PY, "-c", COLD], capture_output=True, text=True, timeout=120,
                             env={**os.environ, **env}, cwd=ROOT)  # fmt: skip
        assert run.stdout.strip() == expected, (env, run.stderr)


def test_operator_log_of_a_service(tmp_path):
    svc = Service(tmp_path, "--models", "panda", "--workers", "1", "--no-data-dir",
                  "--log-level", "debug").ready()  # fmt: skip
    try:
        records = svc.records()
        where = next(r for r in records if r.get("msg", "").startswith("zenoh peer: listening"))
        assert where["listen"] == [svc.endpoint] and where["connect"] == []
        assert svc.endpoint in where["msg"] and where["level"] == "info"
        assert not any("compil" in r.get("msg", "") for r in records)  # the cache is warm

        with IKClient(svc.endpoint) as ik:
            ik.solve("panda", [0.4, 0.1, 0.5], [1, 0, 0, 0])
            names = ik.describe("panda").joint_names
        with zenoh.open(zconf(svc.endpoint)) as z:
            replies = list(z.get("ik/v1/nosuch/svc/info", payload=msgpack.packb(
                {"v": 1, "request_id": "bad-1"}), timeout=10))  # fmt: skip
            assert replies
            with open_session(z, "panda", rate_hz=100) as s:
                s.send_state(names, [0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8])
                s.wait_ready(10)
                sid = s.sid

        def closed_line() -> bool:
            return any(
                r.get("session") == sid and "reason" in r for r in lines(svc, "ik_service.sessions")
            )

        poll(closed_line, 10, "the session's closed line")

        requests = lines(svc, "ik_service.requests")
        solve = next(r for r in requests if r["key"] == "ik/v1/panda/svc/solve")
        assert solve["level"] == "debug" and solve["outcome"] == "SUCCESS"
        assert solve["status"] == "solved" and solve["duration_ms"] > 0 and solve["request_id"]
        bad = next(r for r in requests if r.get("request_id") == "bad-1")
        assert bad["outcome"] == "INVALID_GROUP_NAME"
        opened = next(r for r in requests if r["key"].endswith("session/open"))
        assert opened["session"] == sid

        opened, closed = [r for r in lines(svc, "ik_service.sessions") if r["session"] == sid]
        assert opened["level"] == closed["level"] == "info"
        assert opened["state"] == "waiting_for_state" and opened["initial"] is False
        assert opened["model"] == "panda" and opened["rate_hz"] == 100
        assert closed["reason"] == "closed_by_client" and closed["duration_s"] > 0
        assert closed["ticks"] > 0 and closed["states"] >= 1
    finally:
        assert svc.stop() == 0
