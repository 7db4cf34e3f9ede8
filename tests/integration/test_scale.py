"""Instances in client mode behind one router: own keys, a batch spread over them, one killed.

Real processes: a zenoh router, two ``ik-service`` instances started with ``--mode client
--connect ROUTER`` and no ``--listen`` (so they bind nothing), and the test's ``IKClient`` in
client mode. Order is checked in-process: each result's solution, put through the real panda
model's forward kinematics, lands on its own target.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from conftest import PY, Proc, Raw, free_port, poll, zconf
from ik_contract import keys

from ik_client import IKClient
from ik_service.models import Registry
from ik_service.solver import pose_to_lists

pytestmark = pytest.mark.integration

POSITION_ONLY = (1.0, 0.0)


class Instance(Proc):
    """An ``ik-service`` in client mode behind ``router`` with no listen endpoint of its own."""

    def __init__(self, tmp: Path, router: str, name: str) -> None:
        args = [PY, "-m", "ik_service.wire.main", "--mode", "client", "--connect", router,
                "--models", "panda", "--workers", "1", "--no-data-dir"]  # fmt: skip
        super().__init__(args, tmp / f"{name}.log")

    @property
    def zid(self) -> str:
        return str(next(r for r in self.records() if r.get("msg") == "service up")["zid"])


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, list[Instance]]]:
    """A router and two client-mode instances, ready (the kill test, last, ends one)."""
    tmp_path = tmp_path_factory.mktemp("cluster")
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    router = Proc([PY, "-m", "ik_client.router", "--listen", router_ep], tmp_path / "router.log")
    instances: list[Instance] = []
    try:
        instances = [Instance(tmp_path, router_ep, n) for n in ("a", "b")]
        for inst in instances:
            inst.wait_for('"msg": "ready"', 120)
        yield router_ep, instances
    finally:
        for inst in instances:
            inst.stop()
        router.stop()


def targets(n: int) -> tuple[list[dict[str, Any]], Any]:
    robot = Registry.with_presets(["panda"]).get("panda")
    rng = np.random.default_rng(7)
    out = []
    for _ in range(n):
        p, q = pose_to_lists(robot.fk(robot.random_values(rng)))
        out.append({"position": p, "orientation": q})
    return out, robot


def assert_in_order(results: list[Any], wanted: list[dict[str, Any]], robot: Any) -> None:
    assert len(results) == len(wanted)
    for i, (r, t) in enumerate(zip(results, wanted, strict=True)):
        assert r.success, f"target {i}: {r.name} {r.message}"
        p, _ = pose_to_lists(robot.fk(np.asarray(r.positions)))
        assert np.allclose(p, t["position"], atol=1e-3), f"result {i} is not target {i}'s"


def test_client_mode_instances_share_a_machine_and_answer_on_their_own_keys(
    cluster: tuple[str, list[Instance]],
) -> None:
    router_ep, instances = cluster
    zids = {inst.zid for inst in instances}
    assert len(zids) == 2
    for inst in instances:
        assert "in use" not in inst.text()
    with zenoh.open(zconf(router_ep, mode="client")) as z:
        raw = Raw(z)
        poll(lambda: len(list(z.liveliness().get(keys.service_alive(), timeout=1.0))) == 2, 15,
             "both tokens")  # fmt: skip
        for zid in zids:
            r = raw.ask(keys.instance_svc("panda", "solve", zid),
                        {"v": 1, "request_id": zid, "target": targets(1)[0][0]})  # fmt: skip
            assert r["request_id"] == zid and r["error_code"] == 1
        infos = raw.replies(keys.svc("panda", "info"), {"v": 1})
        assert infos  # the shared key still answers (one instance)


def test_a_batch_is_spread_over_both_and_survives_one_being_killed(
    cluster: tuple[str, list[Instance]],
) -> None:
    router_ep, instances = cluster
    wanted, robot = targets(1200)
    with IKClient(router_ep, mode="client", timeout=10.0) as ik:
        poll(lambda: len(ik.services()) == 2, 15, "both instances seen by the client")
        first = ik.solve_batch("panda", wanted[:600], chunk=20, weights=POSITION_ONLY)
        shares = dict(ik.last_shares)
        assert_in_order(first, wanted[:600], robot)
        assert set(shares) == {i.zid for i in instances}
        assert all(v > 0 for v in shares.values()) and sum(shares.values()) == 600
        stream = ik.solve_stream("panda", iter(wanted), chunk=20, weights=POSITION_ONLY)
        results = []
        for r in stream:
            results.append(r)
            if len(results) == 300:
                instances[0].proc.send_signal(signal.SIGKILL)
        assert_in_order(results, wanted, robot)
        assert stream.count == len(wanted) and sum(stream.shares.values()) == len(wanted)
        assert stream.shares[instances[1].zid] > 0


def test_ik_batch_streams_a_file_to_results_and_resumes(service: Any, tmp_path: Path) -> None:
    import json
    import subprocess

    wanted, robot = targets(250)
    src = tmp_path / "targets.jsonl"
    src.write_text("".join(json.dumps(t) + "\n" for t in wanted))
    out = tmp_path / "results.jsonl"
    ik = [PY, "-m", "ik_client.cli", "--connect", service.endpoint, "--timeout", "10", "batch",
          "panda", str(src), str(out), "--chunk", "40", "--timeout-ms", "1000",
          "--json"]  # fmt: skip
    done = subprocess.run(ik, capture_output=True, text=True, timeout=300, check=True)
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["targets"] == 250 and sum(summary["shares"].values()) == 250
    assert "\r" not in done.stderr  # no progress bar off a terminal
    lines = out.read_text().splitlines()
    assert [json.loads(x)["index"] for x in lines] == list(range(250))
    # an interrupted run: keep 100 whole lines and a torn one, then resume
    out.write_text("\n".join(lines[:100]) + "\n" + lines[100][:10])
    done = subprocess.run([*ik, "--resume"], capture_output=True, text=True, timeout=300,
                          check=True)  # fmt: skip
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["skipped"] == 100 and summary["targets"] == 150
    rows = [json.loads(x) for x in out.read_text().splitlines()]
    assert [r["index"] for r in rows] == list(range(250))

    class R:  # the fields assert_in_order reads
        def __init__(self, row: dict[str, Any]) -> None:
            self.success, self.positions = row["success"], row["positions"]
            self.name = self.message = ""

    assert_in_order([R(r) for r in rows], wanted, robot)
    # .npy in, .npy out
    arr = np.array([[*t["position"], *t["orientation"]] for t in wanted[:30]])
    np.save(tmp_path / "t.npy", arr)
    ik_npy = [*ik[:8], "panda", str(tmp_path / "t.npy"), str(tmp_path / "r.npy"), *ik[-3:]]
    subprocess.run(ik_npy, capture_output=True, text=True, timeout=300, check=True)
    res = np.load(tmp_path / "r.npy")
    assert res.shape == (30, 4 + 7) and res[:, 0].all()


def test_a_peer_whose_listen_port_is_taken_says_what_to_do(tmp_path: Path) -> None:
    import socket
    import subprocess

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        done = subprocess.run(
            [PY, "-m", "ik_service.wire.main", "--listen", ep, "--models", "ur5", "--workers",
             "1", "--no-data-dir"],
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
    assert done.returncode == 1
    assert "listen endpoint is taken" in done.stderr and "--mode client" in done.stderr
    assert ".rs:" not in done.stderr.split("cannot start", 1)[1].split("\n", 1)[0]
