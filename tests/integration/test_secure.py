"""The secure profile end to end: real certificates, a real router with the ACL, a real ik-service.

The module shares one router and one service started with the README's three commands
("Secure deployment"): ``make_certs.py --out secure/`` (here a tmp folder, a free port and two
extra client certificates), ``python -m ik_client.router --config secure/router.json5`` and
``ik-service --config secure/service.json5`` (as ``python -m ik_service.wire.main``); the README's
``ik --config secure/operator.json5 solve ...`` runs in the CLI test. Each role connects with its
own rendered config.

Negative checks ("X never arrives") are made against a positive control taken the same way: a
forged message that the router would forward has to arrive before a genuine one sent after it on
the same path, so waiting for the genuine one bounds the wait (no sleeps).
"""

from __future__ import annotations

import json
import os
import shlex
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zenoh
from conftest import PY, ROOT, Proc, free_port, poll

from ik_client import AccessDeniedError, ConnectError, IKClient, NoServiceError
from ik_client.session import mid_limit_initial


def mid(client):
    """A demo start (no robot here): the mid-limit pose of panda as ``initial``."""
    return mid_limit_initial(client, "panda")


pytestmark = pytest.mark.integration

MAKE_CERTS = ROOT / "docker" / "secure" / "make_certs.py"
TARGET = {"position": [0.4, 0.1, 0.5], "orientation": [1, 0, 0, 0]}
TWO_LINK = (
    '<robot name="t"><link name="base"/><link name="l1"/><link name="tool"/>'
    '<joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>'
    '<limit lower="-3" upper="3" effort="1" velocity="2"/></joint>'
    '<joint name="j2" type="revolute"><parent link="l1"/><child link="tool"/>'
    '<origin xyz="0.5 0 0"/>'
    '<axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="2"/></joint></robot>'
)


class LoggedProc(Proc):
    """A child process with stdout and stderr in one log file (zenoh logs to stdout)."""

    def __init__(self, args: list[str], log: Path, **env_vars: str) -> None:
        self.args = args
        self.log = log
        self._file = open(log, "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1", **env_vars)
        self.proc = subprocess.Popen(
            args, cwd=ROOT, stdout=self._file, stderr=subprocess.STDOUT, env=env
        )


def readme_commands() -> list[list[str]]:
    """The commands of the README's two secure-deployment blocks (a trailing ``&`` dropped)."""
    section = (ROOT / "README.md").read_text().split("### Secure deployment", 1)[1]
    blocks = [b.split("```", 1)[0] for b in section.split("```sh\n")[1:3]]
    out = []
    for line in "".join(blocks).splitlines():
        command = line.split("#", 1)[0].strip().removesuffix("&")
        if command:
            out.append(shlex.split(command))
    return out


README = readme_commands()


def in_dir(args: list[str], folder: Path) -> list[str]:
    """The README's arguments with its ``secure/`` folder replaced by ``folder``."""
    return [str(folder / a.removeprefix("secure/")) if a.startswith("secure/") else a for a in args]


def make_profile(out: Path, port: int, *extra: str) -> Path:
    subprocess.run(
        [PY, str(MAKE_CERTS), "--out", str(out), "--listen", f"tls/127.0.0.1:{port}", *extra],
        check=True,
        timeout=60,
        capture_output=True,
    )
    return out


def tcp_open(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


@dataclass
class Secure:
    dir: Path
    port: int
    router: LoggedProc
    service: LoggedProc

    def config(self, name: str) -> str:
        return str(self.dir / f"{name}.json5")

    def open(self, name: str) -> zenoh.Session:
        return zenoh.open(zenoh.Config.from_file(self.config(name)))

    def client(self, name: str, timeout: float = 10.0) -> IKClient:
        return IKClient(config=self.config(name), timeout=timeout)

    @property
    def zid(self) -> str:
        up = next(r for r in self.service.records() if r.get("msg") == "service up")
        return str(up["zid"])


@pytest.fixture(scope="module")
def secure(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Secure]:
    tmp = tmp_path_factory.mktemp("secure")
    port = free_port()
    make, router_cmd, service_cmd, _ik = README
    assert make == ["python", "docker/secure/make_certs.py", "--out", "secure/"]
    assert router_cmd[:3] == ["python", "-m", "ik_client.router"]
    assert service_cmd[0] == "ik-service"
    # mallory holds an admin certificate and eve an operator one: both try to forge below.
    extra = ("--client", "mallory=admin", "--client", "eve=operator")
    out = make_profile(tmp / "profile", port, *extra)
    router = LoggedProc([PY, *in_dir(router_cmd[1:], out)], tmp / "router.log", RUST_LOG="warn")
    service = None
    try:
        poll(lambda: router.proc.poll() is None and tcp_open(port), 20, "the router's TLS port")
        service = LoggedProc(
            [PY, "-m", "ik_service.wire.main", *in_dir(service_cmd[1:], out),
             "--models", "panda", "--workers", "1"],
            tmp / "service.log",
            XDG_STATE_HOME=str(tmp / "state"),  # whatever it keeps stays in the test's folder
        )  # fmt: skip
        service.wait_for('"msg": "ready"', 120)
        yield Secure(out, port, router, service)
    finally:
        rc = service.stop() if service is not None else 0
        router.stop()
        assert rc == 0, f"ik-service did not stop cleanly (rc {rc}):\n{service and service.text()}"


def decode(reply: Any) -> dict[str, Any]:
    assert reply.ok is not None, reply.err.payload.to_bytes()
    out: dict[str, Any] = msgpack.unpackb(reply.ok.payload.to_bytes())
    return out


def all_replies(z: zenoh.Session, key: str, body: dict[str, Any]) -> list[Any]:
    """Every reply from every other process's queryable that receives the query (target ALL)."""
    return list(
        z.get(
            key,
            payload=msgpack.packb({"v": 1, **body}),
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            allowed_destination=zenoh.Locality.REMOTE,
            timeout=10,
        )
    )


def round_trip(z: zenoh.Session) -> None:
    """One info query through the router and the service: whatever this session sent before it
    (same link, same priority) has been processed by the router when the reply is back."""
    (reply,) = all_replies(z, "ik/v1/panda/svc/info", {})
    assert decode(reply)["error_code"] == 1


# -- who may connect ----------------------------------------------------------------------------


def _config(secure: Secure, proto: str, mode: str = "client", **tls: Any) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([f"{proto}/127.0.0.1:{secure.port}"]))
    for key, value in tls.items():
        conf.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
    return conf


def test_a_client_without_a_valid_certificate_cannot_connect(
    secure: Secure, tmp_path: Path
) -> None:
    ca = str(secure.dir / "ca.crt")
    other = make_profile(tmp_path / "other", secure.port)  # a certificate from another CA
    refused = {
        "plain tcp": _config(secure, "tcp"),
        "tls without a client certificate": _config(secure, "tls", root_ca_certificate=ca),
        "mtls without a client certificate": _config(
            secure, "tls", root_ca_certificate=ca, enable_mtls=True
        ),
        "a certificate of another CA": zenoh.Config.from_file(str(other / "operator.json5")),
        "the router's own certificate as a client's": _config(
            secure,
            "tls",
            root_ca_certificate=ca,
            enable_mtls=True,
            connect_certificate=str(secure.dir / "router.crt"),
            connect_private_key=str(secure.dir / "router.key"),
        ),
    }
    for what, conf in refused.items():
        with pytest.raises(zenoh.ZError):
            zenoh.open(conf).close()
            pytest.fail(f"{what}: the router accepted the session")
    # The router's log (RUST_LOG=warn) names the causes, as SECURITY.md says.
    poll(lambda: "peer sent no certificates" in secure.router.text(), 10, "the router's warning")
    assert "invalid peer certificate" in secure.router.text()
    # The client library says the endpoint is there but refused the link.
    with pytest.raises(ConnectError, match="refused the zenoh link"):
        IKClient(config=str(other / "operator.json5")).open()
    # A peer-mode session opens (peers do not need a connection to start) but gets nothing.
    with zenoh.open(_config(secure, "tcp", mode="peer")) as z:
        assert list(z.liveliness().get("ik/v1/alive/service/*", timeout=0.5)) == []
        replies = list(z.get("ik/v1/panda/svc/info", payload=msgpack.packb({"v": 1}), timeout=0.5))
        assert [r for r in replies if r.ok is not None] == []
    # The genuine operator certificate connects and sees the service.
    with secure.open("operator") as z:
        tokens = list(z.liveliness().get("ik/v1/alive/service/*", timeout=5))
        assert [str(t.ok.key_expr) for t in tokens] == [f"ik/v1/alive/service/{secure.zid}"]


def listening_ports(pid: int) -> set[int]:
    """TCP ports a process listens on (Linux /proc: its socket inodes in state LISTEN)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:  # 0A: LISTEN
                ports.add(int(f[1].rsplit(":", 1)[1], 16))
    return ports


def test_only_the_router_listens(secure: Secure) -> None:
    """The service is a zenoh client of the router: nothing can reach it around the ACL."""
    assert listening_ports(secure.service.proc.pid) == set()
    assert listening_ports(secure.router.proc.pid) == {secure.port}


# -- what each role may do ------------------------------------------------------------------------


def test_observer_reads_info_but_cannot_solve_or_open_sessions(secure: Secure) -> None:
    with secure.client("observer") as ik:
        assert [m.model for m in ik.models()] == ["panda"]
        assert ik.describe("panda").dof == 7
        for call in (
            lambda: ik.solve("panda", TARGET["position"], TARGET["orientation"]),
            lambda: ik.fk("panda", [0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8]),
            lambda: ik.request("ik/v1/panda/svc/session/open", {}),
            lambda: ik.open_session("panda"),
            lambda: ik.register("tl", TWO_LINK, "tool"),
        ):
            t0 = time.monotonic()
            with pytest.raises(AccessDeniedError, match="access denied") as info:
                call()
            # A denial ends long before the client's 10 s timeout (zenoh's final reply at once).
            assert time.monotonic() - t0 < 5.0
            assert info.value.services == (secure.zid,)
        # A key nothing serves is still "no service", not a denial.
        with pytest.raises(NoServiceError):
            ik.request("ik/v1/panda/nosuch", {})


def test_operator_may_not_register_but_admin_may(secure: Secure) -> None:
    with secure.client("operator") as op, secure.client("admin") as admin:
        for key in ("ik/v1/tl/svc/register", "ik/v1/panda/svc/unregister"):
            with pytest.raises(AccessDeniedError) as info:
                op.request(key, {"urdf": TWO_LINK, "tip": "tool"})
            assert info.value.key == key
        info_tl = admin.register("tl", TWO_LINK, "tool")
        assert info_tl.model == "tl" and info_tl.dof == 2
        # unregister reaches the service for an admin (whatever the service answers).
        raw = admin.request_raw("ik/v1/tl-nope/svc/unregister", {})
        assert isinstance(raw["error_code"], int)
        # the operator may use the model the admin registered
        pose = op.fk("tl", {"j1": 0.2, "j2": 0.4}).pose
        assert op.solve("tl", pose, timeout_ms=50).success
        # the registered models' URDF text, which instances share, is for the service only
        for who in (op, admin):
            with pytest.raises(AccessDeniedError):
                who.request("ik/v1/tl/svc/definition", {})


def test_cli_reports_a_denial_with_its_own_status(secure: Secure) -> None:
    solve = ["solve", "panda", "--pos", "0.4", "0.1", "0.5", "--quat", "1", "0", "0", "0"]
    denied = subprocess.run(
        [PY, "-m", "ik_client.cli", "--config", secure.config("observer"), *solve],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert denied.returncode == 4, denied.stderr
    assert "access denied" in denied.stderr and "ik/v1/panda/svc/solve" in denied.stderr
    ik = README[3]
    assert ik[0] == "ik" and ik[1:3] == ["--config", "secure/operator.json5"]
    ok = subprocess.run(
        [PY, "-m", "ik_client.cli", *in_dir(ik[1:], secure.dir), "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["error_name"] == "SUCCESS"


def test_operator_solves_and_streams_end_to_end(secure: Secure) -> None:
    with secure.client("operator") as ik:
        r = ik.solve("panda", TARGET["position"], TARGET["orientation"], timeout_ms=50)
        assert r.success and r.position_residual < 1e-4
        fk = ik.fk("panda", r.solution)
        assert (
            max(abs(a - b) for a, b in zip(fk.pose.position, TARGET["position"], strict=True))
            < 1e-4
        )
        with ik.open_session("panda", rate_hz=100, stale_timeout=5.0, initial=mid(ik)) as s:
            start = s.pose
            assert start is not None
            x, y, z = start["position"]
            goal = {"position": [x, y, z - 0.05], "orientation": start["orientation"]}

            def tracking() -> dict[str, Any] | None:
                s.send_target(goal)  # a target stream, as a teleoperation device sends
                for ref in s.drain():
                    if ref["state"] == "tracking" and (ref["pos_err"] or 1.0) < 5e-3:
                        return ref
                return None

            tracked = poll(tracking, 20, "a reference that tracks the operator's target")
            assert tracked["session"] == s.sid
            s.update({"velocity_scale": 0.5})
            assert s.params["velocity_scale"] == 0.5
            s.close()  # raises unless the service answered SUCCESS


# -- forgery --------------------------------------------------------------------------------------


def _status_after(s: Any, t_ns: int, timeout: float = 10.0) -> dict[str, Any]:
    st = s.wait_status(lambda st: st["stamp_ns"] > t_ns, timeout=timeout)
    assert st is not None, "no status message"
    return dict(st)


def test_observer_targets_never_reach_the_service(secure: Secure) -> None:
    with secure.client("operator") as op, secure.open("observer") as zo, secure.open("eve") as ze:
        s = op.open_session("panda", rate_hz=100, stale_timeout=5.0, initial=mid(op))
        try:
            before = _status_after(s, time.time_ns())

            def counted(st: dict[str, Any]) -> int:  # targets the service saw, valid or not
                return int(st["targets"]) + int(st["rejected"])

            msg = {"seq": 10**6, "pose": s.pose, "stamp_ns": time.time_ns()}
            # The observer publishes targets and states, then makes a round trip.
            pub_t = zo.declare_publisher(s.keys["target"])
            pub_s = zo.declare_publisher(s.keys["state"])
            for i in range(5):
                pub_t.put(msgpack.packb({**msg, "seq": 10**6 + i}))
                pub_s.put(msgpack.packb({"seq": 10**6 + i, "joints": {"name": [], "position": []}}))
            round_trip(zo)
            after = _status_after(s, time.time_ns())
            assert counted(after) == counted(before), (before, after)
            # Positive control: the same procedure from an operator certificate does arrive.
            control = ze.declare_publisher(s.keys["target"])
            seq = iter(range(2 * 10**6, 3 * 10**6))

            def control_counted() -> bool:  # targets are sent best-effort (DROP): keep sending
                control.put(msgpack.packb({**msg, "seq": next(seq)}))
                round_trip(ze)
                return counted(_status_after(s, time.time_ns())) > counted(before)

            poll(control_counted, 20, "the operator's target to be counted by the service")
        finally:
            s.close()


def test_nobody_but_the_service_reads_targets_or_session_tokens(secure: Secure) -> None:
    got: dict[str, list[str]] = {"observer": [], "eve": [], "mallory": []}
    sessions = {name: secure.open(name) for name in got}
    try:
        subs = [
            z.declare_subscriber("ik/v1/*/sess/*/target", lambda smp, n=n: got[n].append("t"))
            for n, z in sessions.items()
        ] + [
            z.liveliness().declare_subscriber(
                "ik/v1/**", lambda smp, n=n: got[n].append(str(smp.key_expr)), history=True
            )
            for n, z in sessions.items()
        ]
        with secure.client("operator") as op:
            s = op.open_session("panda", rate_hz=100, stale_timeout=5.0, initial=mid(op))
            try:
                before = _status_after(s, time.time_ns())["targets"]

                def five_counted() -> bool:  # targets are sent best-effort (DROP): keep sending
                    s.send_target(s.pose)
                    return int(_status_after(s, time.time_ns())["targets"]) >= before + 5

                poll(five_counted, 20, "the service to count five targets")
                for z in sessions.values():
                    round_trip(z)
                    assert list(z.liveliness().get("ik/v1/*/sess/**", timeout=2)) == []
                    # positive control: the same session does see the service's token
                    assert list(z.liveliness().get("ik/v1/alive/service/*", timeout=2))
            finally:
                s.close()
        assert got == {"observer": [], "eve": [], "mallory": []}
        for sub in subs:
            sub.undeclare()
    finally:
        for z in sessions.values():
            z.close()


def test_forged_references_and_replies_are_impossible(secure: Secure) -> None:
    """Even an admin certificate (mallory) cannot act as the service."""
    hits: list[str] = []

    def forge(query: zenoh.Query) -> None:
        hits.append(str(query.key_expr))
        reply = {"v": 1, "error_code": 1, "error_name": "SUCCESS", "message": "forged"}
        query.reply(query.key_expr, msgpack.packb(reply))

    with secure.open("mallory") as zm, secure.open("eve") as ze, secure.open("observer") as zo:
        entities = [
            z.declare_queryable(key, forge, complete=True)
            for z in (zm, ze)
            for key in ("ik/v1/panda/svc/solve", "ik/v1/**")
        ] + [
            z.liveliness().declare_token(f"ik/v1/alive/service/forged{i}")
            for i, z in enumerate((zm, ze))
        ]
        with secure.client("operator") as op:
            round_trip(zm)
            round_trip(ze)
            # Only the genuine service is alive, and only it answers, even to target ALL.
            assert op.services() == [secure.zid]
            for i in range(10):
                replies = all_replies(
                    op._z(), "ik/v1/panda/svc/solve", {"request_id": i, "target": TARGET}
                )
                assert [decode(r)["request_id"] for r in replies] == [i]
                assert decode(replies[0])["message"] != "forged"
            assert op.solve("panda", TARGET["position"], TARGET["orientation"]).success
            assert hits == []

            # Forged references: a subscriber (observer, and the session's own client) only ever
            # sees the service's. Mallory publishes, makes a round trip, and then the next genuine
            # references (same priority from the router on) prove a forged one would have come.
            seen: list[dict[str, Any]] = []
            s = op.open_session("panda", rate_hz=100, stale_timeout=5.0, initial=mid(op))
            try:
                sub = zo.declare_subscriber(
                    s.keys["ref"], lambda smp: seen.append(msgpack.unpackb(smp.payload.to_bytes()))
                )
                poll(lambda: len(seen) > 3, 10, "genuine references at the observer")
                forged = {"session": s.sid, "seq": 0, "state": "FORGED", "position": [9.9] * 7}
                pubs = [
                    z.declare_publisher(s.keys[k], priority=zenoh.Priority.REAL_TIME)
                    for z in (zm, ze)
                    for k in ("ref", "status")
                ]
                for p in pubs:
                    for _ in range(5):
                        p.put(msgpack.packb(forged))
                round_trip(zm)
                round_trip(ze)
                mark = len(seen)
                poll(lambda: len(seen) >= mark + 10, 10, "genuine references after the forgery")
                assert [r for r in seen if r.get("state") == "FORGED"] == []
                assert [r for r in s.drain() if r.get("state") == "FORGED"] == []
                st = s.status
                assert st is not None and st.get("state") != "FORGED"
                sub.undeclare()
                for p in pubs:
                    p.undeclare()
            finally:
                s.close()
        for e in entities:
            e.undeclare()
