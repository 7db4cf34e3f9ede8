"""Registered models persist: real services with data dirs, kill -9, restarts, a later instance.

Every service runs as its own ``ik-service`` process on a free loopback port (multicast off) with
its own data dir under the test's tmp dir (conftest ``Service``).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zenoh
from conftest import PY, Proc, Raw, Service, free_port, poll, zconf

from ik_client import (
    IKClient,
    ModelExistsError,
    ModelNotFoundError,
    ModelReadOnlyError,
)
from ik_client.session import mid_limit_initial

pytestmark = pytest.mark.integration


def two_link(upper: float = 3.0, length: float = 0.5) -> str:
    joint = (
        '<joint name="{n}" type="revolute"><parent link="{p}"/><child link="{c}"/>{o}'
        '<axis xyz="0 0 1"/><limit lower="-3" upper="{u}" effort="1" velocity="2"/></joint>'
    )
    return (
        '<robot name="t"><link name="base"/><link name="l1"/><link name="tool"/>'
        + joint.format(n="j1", p="base", c="l1", o="", u=upper)
        + joint.format(n="j2", p="l1", c="tool", o=f'<origin xyz="{length} 0 0"/>', u=upper)
        + "</robot>"
    )


def canonical_sha256(urdf: str, tip: str, tips=(), lock=(), description: str = "") -> str:
    """The documented hash: SHA-256 of the canonical registration JSON."""
    reg = {"urdf": urdf, "tip": tip, "tips": list(tips), "lock": sorted(lock),
           "description": description}  # fmt: skip
    text = json.dumps(reg, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode()).hexdigest()


def record_of(svc: Service, model: str) -> dict[str, Any]:
    assert svc.data_dir is not None
    return json.loads((svc.data_dir / "models" / f"{model}.json").read_text())


def logged(svc: Service, msg: str) -> list[dict[str, Any]]:
    return [r for r in svc.records() if r.get("msg") == msg]


def everyone(z: zenoh.Session, key: str, body: dict[str, Any] | None = None) -> list[dict]:
    """Every instance's reply (target ALL), decoded."""
    replies = z.get(
        key,
        payload=msgpack.packb(body or {"v": 1}),
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=10,
    )
    return [msgpack.unpackb(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]


def start(tmp: Path, *args: str, name: str = "svc", **kw: Any) -> Service:
    return Service(tmp, "--models", "panda", "--workers", "1", *args, name=name, **kw).ready()


def tool_x(ik: IKClient, model: str, q: tuple[float, float] = (0.0, 0.0)) -> float:
    return ik.fk(model, {"j1": q[0], "j2": q[1]}).pose.position[0]


def test_a_registered_model_survives_kill_9_and_a_restart(tmp_path: Path) -> None:
    svc = start(tmp_path)
    try:
        with IKClient(svc.endpoint) as ik:
            info = ik.register("arm", two_link(), "tool", description="two links")
            assert info.joint_names == ["j1", "j2"]
        rec = record_of(svc, "arm")
        assert rec["state"] == "registered" and rec["model"] == "arm"
        assert rec["sha256"] == canonical_sha256(two_link(), "tool", description="two links")
        workers = svc.up["worker_pids"]
        svc.proc.send_signal(signal.SIGKILL)
        assert svc.proc.wait(timeout=10) == -signal.SIGKILL
        poll(lambda: not any(Path(f"/proc/{p}").exists() for p in workers), 20, "workers to exit")
    finally:
        svc.stop()
    again = start(tmp_path)  # the same data dir
    try:
        loaded = logged(again, "stored model loaded")
        # the record proves the model passed the capped child build here: no child at start
        assert [(r["model"], r["child_build"]) for r in loaded] == [("arm", False)]
        with IKClient(again.endpoint) as ik:
            assert [m.model for m in ik.models()] == ["arm", "panda"]
            info = ik.describe("arm")
            assert info.description == "two links" and info.joint_names == ["j1", "j2"]
            assert abs(tool_x(ik, "arm") - 0.5) < 1e-9
            target = ik.fk("arm", {"j1": 0.4, "j2": 0.9}).pose
            r = ik.solve("arm", target, weights=(1.0, 0.0), timeout_ms=50)
            assert r.success, r
    finally:
        assert again.stop() == 0


def test_registering_again_is_idempotent_and_replace_swaps_the_model(tmp_path: Path) -> None:
    svc = start(tmp_path)
    try:
        with IKClient(svc.endpoint) as ik:
            first = ik.register("arm", two_link(), "tool")
            same = ik.register("arm", two_link(), "tool")
            assert same == first
            assert len(logged(svc, "model registered")) == 1  # built once
            with pytest.raises(ModelExistsError, match="replace: true"):
                ik.register("arm", two_link(upper=2.5), "tool")
            with pytest.raises(ModelReadOnlyError, match="preset"):
                ik.register("panda", two_link(), "tool", replace=True)
            with pytest.raises(ModelExistsError, match="preset"):
                ik.register("panda", two_link(), "tool")
            with ik.open_session(
                "arm", rate_hz=100, initial=mid_limit_initial(ik, "arm")
            ) as session:
                poll(lambda: session.status, 10, "the session's first status")
                new = ik.register("arm", two_link(upper=2.5, length=0.7), "tool", replace=True)
                assert [j.upper for j in new.joints] == [2.5, 2.5]
                closed = session.wait_status(lambda s: s["state"] == "closed", timeout=10)
                assert closed is not None and closed["reason"] == "model_replaced", session.status
            assert [j.upper for j in ik.describe("arm").joints] == [2.5, 2.5]
            assert abs(tool_x(ik, "arm") - 0.7) < 1e-9  # fk on the new model, in-process
            target = ik.fk("arm", {"j1": 0.3, "j2": 1.1}).pose
            # the first pass and the workers alike solve on the new model
            for timeout_ms in (50, 1000):
                r = ik.solve("arm", target, weights=(1.0, 0.0), timeout_ms=timeout_ms)
                assert r.success and max(abs(v) for v in r.solution.values()) <= 2.5
            batch = ik.solve_batch("arm", [target] * 4, weights=(1.0, 0.0), timeout_ms=50)
            assert all(x.success for x in batch)
        assert record_of(svc, "arm")["sha256"] == canonical_sha256(
            two_link(upper=2.5, length=0.7), "tool"
        )
    finally:
        assert svc.stop() == 0
    again = start(tmp_path)
    try:
        with IKClient(again.endpoint) as ik:
            assert abs(tool_x(ik, "arm") - 0.7) < 1e-9  # the replacement survived the restart
    finally:
        assert again.stop() == 0


def test_unregister_removes_the_model_and_closes_its_sessions(tmp_path: Path) -> None:
    svc = start(tmp_path)
    try:
        with IKClient(svc.endpoint) as ik:
            ik.register("arm", two_link(), "tool")
            with ik.open_session(
                "arm", rate_hz=100, initial=mid_limit_initial(ik, "arm")
            ) as session:
                poll(lambda: session.status, 10, "the session's first status")
                gone = ik.unregister("arm")
                assert gone.model == "arm" and gone.sessions_closed == 1
                closed = session.wait_status(lambda s: s["state"] == "closed", timeout=10)
                assert closed is not None and closed["reason"] == "model_unregistered"
            with pytest.raises(ModelNotFoundError):
                ik.describe("arm")
            with pytest.raises(ModelNotFoundError):
                ik.solve("arm", [1.0, 0.0, 0.0], [0, 0, 0, 1])
            with pytest.raises(ModelNotFoundError):
                ik.unregister("arm")
            with pytest.raises(ModelReadOnlyError, match="preset"):
                ik.unregister("panda")
            assert [m.model for m in ik.models()] == ["panda"]
            assert ik.solve("panda", [0.4, 0.1, 0.5], [1, 0, 0, 0]).success
        rec = record_of(svc, "arm")
        assert rec["state"] == "unregistered" and rec["registration"] is None
        with zenoh.open(zconf(svc.endpoint)) as z:
            raw = Raw(z)
            bad = raw.ask("ik/v1/arm/svc/unregister", {"v": 1, "bogus": 1})
            assert bad["error_name"] == "MALFORMED_REQUEST" and "bogus" in bad["message"]
    finally:
        assert svc.stop() == 0
    again = start(tmp_path)
    try:
        with IKClient(again.endpoint) as ik:
            assert [m.model for m in ik.models()] == ["panda"]  # stays unregistered
            ik.register("arm", two_link(length=0.9), "tool")  # the id can be used again
            assert abs(tool_x(ik, "arm") - 0.9) < 1e-9
        # the same from the command line
        (tmp_path / "arm.urdf").write_text(two_link())
        reg = ik_cli(again, "register", "cli_arm", str(tmp_path / "arm.urdf"), "--tip", "tool",
                     "--json")  # fmt: skip
        assert reg.returncode == 0, reg.stderr
        assert json.loads(reg.stdout)["model"] == "cli_arm"
        out = ik_cli(again, "unregister", "cli_arm")
        assert out.returncode == 0 and "unregistered cli_arm" in out.stdout, out.stderr
        preset = ik_cli(again, "unregister", "panda")
        assert preset.returncode == 2 and "MODEL_READ_ONLY" in preset.stderr  # a refused request
    finally:
        assert again.stop() == 0


def ik_cli(svc: Service, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [PY, "-m", "ik_client.cli", "--connect", svc.endpoint, *args],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_corrupt_and_half_written_records_are_skipped_at_start(tmp_path: Path) -> None:
    svc = start(tmp_path)
    try:
        with IKClient(svc.endpoint) as ik:
            ik.register("good", two_link(), "tool")
    finally:
        assert svc.stop() == 0
    assert svc.data_dir is not None
    models = svc.data_dir / "models"
    good = (models / "good.json").read_text()
    rec = json.loads(good)
    (models / ".half.123.abcd.tmp").write_text(good[: len(good) // 2])  # an unfinished write
    (models / "trunc.json").write_text(good.replace('"good"', '"trunc"')[: len(good) // 2])
    (models / "tampered.json").write_text(
        json.dumps({**rec, "model": "tampered",
                    "registration": {**rec["registration"], "urdf": two_link(length=5.0)}})
    )  # fmt: skip
    (models / "misnamed.json").write_text(good)  # says "good" inside
    axis = two_link().replace('<axis xyz="0 0 1"/>', '<axis xyz="0 0 0"/>', 1)
    (models / "unusable.json").write_text(  # a true hash, a model that fails validation
        json.dumps({**rec, "model": "unusable", "sha256": canonical_sha256(axis, "tool"),
                    "registration": {**rec["registration"], "urdf": axis}})
    )  # fmt: skip
    # as if the last run had died while building "good" in-process: built in the child first
    (svc.data_dir / "loading").write_text("good")
    again = start(tmp_path)
    try:
        loaded = [(r["model"], r["child_build"]) for r in logged(again, "stored model loaded")]
        assert loaded == [("good", True)]
        assert not (svc.data_dir / "loading").exists()
        with IKClient(again.endpoint) as ik:
            assert [m.model for m in ik.models()] == ["good", "panda"]
            assert abs(tool_x(ik, "good") - 0.5) < 1e-9
        skipped = {
            Path(r["path"]).name: r["reason"]
            for r in logged(again, "data dir: record skipped, not loaded")
        }
        assert set(skipped) == {"trunc.json", "tampered.json", "misnamed.json"}, skipped
        assert "JSONDecodeError" in skipped["trunc.json"]
        assert "sha256" in skipped["tampered.json"]
        assert "does not match its name" in skipped["misnamed.json"]
        (unusable,) = logged(again, "stored model skipped, not served")
        assert unusable["model"] == "unusable" and "zero" in unusable["reason"]
        assert [r["path"] for r in logged(again, "data dir: deleting an unfinished write")] == [
            str(models / ".half.123.abcd.tmp")
        ]
        assert not (models / ".half.123.abcd.tmp").exists()
    finally:
        assert again.stop() == 0


def test_a_crash_in_the_middle_of_a_registration_leaves_no_model(tmp_path: Path) -> None:
    # The fault hook kills the service after the record's temporary file is written and fsynced,
    # before it is renamed into place.
    svc = start(tmp_path, env={"IK_SERVICE_TEST_FAULT": "kill-before-rename"})
    try:
        with zenoh.open(zconf(svc.endpoint)) as z:
            replies = Raw(z).replies(
                "ik/v1/arm/svc/register", {"v": 1, "urdf": two_link(), "tip": "tool"}, timeout=30
            )
            assert not [r for r in replies if r.ok is not None]  # never answered SUCCESS
        assert svc.proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        svc.stop()
    assert svc.data_dir is not None
    assert [p.suffix for p in (svc.data_dir / "models").iterdir()] == [".tmp"]
    again = start(tmp_path)
    try:
        assert not list((svc.data_dir / "models").iterdir())
        with IKClient(again.endpoint) as ik:
            assert [m.model for m in ik.models()] == ["panda"]
            ik.register("arm", two_link(), "tool")
            assert abs(tool_x(ik, "arm") - 0.5) < 1e-9
    finally:
        assert again.stop() == 0


def test_a_second_instance_on_the_same_data_dir_is_refused(tmp_path: Path) -> None:
    svc = start(tmp_path)
    try:
        assert svc.data_dir is not None
        other = Service(tmp_path, "--models", "panda", "--workers", "1",
                        "--data-dir", str(svc.data_dir), name="other")  # fmt: skip
        assert other.proc.wait(timeout=60) == 1
        assert f"pid {svc.proc.pid}" in other.text() and "--data-dir" in other.text()
        other.stop()
    finally:
        assert svc.stop() == 0


def test_a_later_instance_serves_the_models_of_the_running_ones(tmp_path: Path) -> None:
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    router = Proc([PY, "-m", "ik_client.router", "--listen", router_ep], tmp_path / "router.log")
    a = b = None
    try:
        a = start(tmp_path, "--connect", router_ep, name="a")
        with IKClient(router_ep, mode="client") as ik, zenoh.open(zconf(router_ep, "client")) as z:
            ik.register("arm", two_link(), "tool")
            ik.register("gone", two_link(length=0.2), "tool")
            ik.unregister("gone")
            b = start(tmp_path, "--connect", router_ep, name="b")
            (synced,) = logged(b, "models taken from other instances")
            assert synced["services"] == [a.up["zid"]]
            assert synced["changed"] == ["arm", "gone"]
            infos = everyone(z, "ik/v1/arm/svc/info")
            assert sorted(i["service"] for i in infos) == sorted([a.up["zid"], b.up["zid"]])
            assert record_of(b, "arm")["sha256"] == record_of(a, "arm")["sha256"]
            assert record_of(b, "gone")["state"] == "unregistered"
            # a replacement made while b is down reaches b when it comes back
            assert b.stop() == 0
            ik.register("arm", two_link(length=0.8), "tool", replace=True)
            b = start(tmp_path, "--connect", router_ep, name="b")
            assert logged(b, "models taken from other instances")[0]["changed"] == ["arm"]
            for info in everyone(z, "ik/v1/arm/svc/fk", {"v": 1, "joints": {
                    "name": ["j1", "j2"], "position": [0.0, 0.0]}}):  # fmt: skip
                assert abs(info["pose"]["position"][0] - 0.8) < 1e-9
            # an unregistration reaches both
            ik.unregister("arm")
            poll(lambda: len(logged(a, "model unregistered")) == 2, 10, "a to unregister")
            poll(lambda: logged(b, "model unregistered"), 10, "b to unregister")
            names = {i["error_name"] for i in everyone(z, "ik/v1/arm/svc/info")}
            assert names == {"INVALID_GROUP_NAME"}
            # a stops; b alone serves what is left, and a comes back without the model
            assert a.stop() == 0
            ik.register("late", two_link(), "tool")
            assert ik.describe("late").service == b.up["zid"]
            a = start(tmp_path, "--connect", router_ep, name="a")
            assert logged(a, "models taken from other instances")[0]["changed"] == ["late"]
            assert {i["service"] for i in everyone(z, "ik/v1/late/svc/info")} == {
                a.up["zid"],
                b.up["zid"],
            }
            assert [m.model for m in ik.models()] == ["late", "panda"]
    finally:
        for s in (a, b):
            if s is not None:
                assert s.stop() == 0, s.text()[-2000:]
        router.stop()
    assert not os.environ.get("IK_SERVICE_TEST_FAULT")


def test_definitions_from_another_instance_are_validated_before_they_are_served(
    tmp_path: Path,
) -> None:
    """A hostile or broken peer: its definitions are checked like registrations, never trusted."""
    from tests.unit import urdf_hostile

    peer_ep = f"tcp/127.0.0.1:{free_port()}"
    conf = zconf(peer_ep)
    conf.insert_json5("listen/endpoints", json.dumps([peer_ep]))
    conf.insert_json5("connect/endpoints", "[]")
    crash = urdf_hostile.chain(4000, "fixed")  # past the loose checks, it kills Pinocchio
    good, other = two_link(), two_link(length=0.3)

    def definition(model: str, urdf: str, tip: str, sha: str | None = None) -> dict:
        return {"v": 1, "request_id": None, "error_code": 1, "error_name": "SUCCESS",
                "message": "", "model": model, "state": "registered", "stamp_ns": 1,
                "sha256": sha or canonical_sha256(urdf, tip),
                "registration": {"urdf": urdf, "tip": tip, "tips": [], "lock": [],
                                 "description": ""}, "service": "peer"}  # fmt: skip

    answers = {
        "good": definition("good", good, "tool"),
        "forged": definition("forged", other, "tool", sha=canonical_sha256(good, "tool")),
        "crash": definition("crash", crash, "l3999"),
        "mislabelled": definition("good", other, "tool"),  # sent on another model's key
    }
    asked = []

    def on_query(query: zenoh.Query) -> None:
        asked.append(str(query.key_expr))
        for key, body in answers.items():
            query.reply(f"ik/v1/{key}/svc/definition", msgpack.packb(body))
        query.drop()

    cfg = tmp_path / "loose.toml"
    cfg.write_text("[limits]\nmax_urdf_bytes = 4000000\nmax_links = 20000\nmax_joints = 20000\n"
                   "max_depth = 100000\nbuild_memory_mb = 1024\n")  # fmt: skip
    with zenoh.open(conf) as z:
        q = z.declare_queryable("ik/v1/*/svc/definition", on_query, complete=False)
        token = z.liveliness().declare_token("ik/v1/alive/service/peer")
        svc = start(tmp_path, "--service-config", str(cfg), "--connect", peer_ep)
        try:
            assert asked == ["ik/v1/*/svc/definition"]
            with IKClient(svc.endpoint) as ik:
                assert abs(tool_x(ik, "good") - 0.5) < 1e-9
                assert sorted(m.model for m in ik.models()) == ["good", "panda"]
            skipped = {
                r["key"]: r["reason"]
                for r in logged(svc, "definition from another instance skipped")
            }
            assert set(skipped) == {
                "ik/v1/forged/svc/definition",
                "ik/v1/mislabelled/svc/definition",
            }
            assert "sha256" in skipped["ik/v1/forged/svc/definition"]
            (refused,) = logged(svc, "model of another instance skipped")
            assert refused["model"] == "crash" and "crashed" in refused["reason"]
            assert svc.proc.poll() is None
            assert record_of(svc, "good")["sha256"] == canonical_sha256(good, "tool")
            assert (
                svc.data_dir is not None and not (svc.data_dir / "models" / "crash.json").exists()
            )
        finally:
            assert svc.stop() == 0
            token.undeclare()
            q.undeclare()
