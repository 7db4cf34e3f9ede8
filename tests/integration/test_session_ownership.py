"""Session ownership: only the client holding a session's token steers, updates or closes it.

An intruder here is another zenoh peer on the same network that knows the session id (it is in
every key and every reference) but not the token of the open reply.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import Raw, Service, poll, zconf

from ik_client.session import mid_limit_initial, open_session

pytestmark = pytest.mark.integration

PY = sys.executable

OWNER = r"""
import json, sys, time, zenoh
from ik_client.session import mid_limit_initial, open_session
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
z = zenoh.open(conf)
s = open_session(z, "panda", rate_hz=200, stale_timeout=30.0, idle_timeout=600.0,
                 initial=mid_limit_initial(z, "panda"))
print(s.sid, s.keys["alive"], flush=True)
for _ in range(6000):  # until killed (bounded: 60 s)
    s.send_target(s.pose)
    time.sleep(0.01)
"""


@pytest.fixture(scope="module")
def endpoint(tmp_path_factory):
    svc = Service(tmp_path_factory.mktemp("owner"), "--models", "panda", "--workers", "1")
    try:
        yield svc.ready().endpoint
    finally:
        assert svc.stop() == 0


def test_an_intruder_cannot_steer_pause_update_or_close_a_session(endpoint):
    with zenoh.open(zconf(endpoint)) as owner_z, zenoh.open(zconf(endpoint)) as intruder_z:
        intruder = Raw(intruder_z)
        with open_session(owner_z, "panda", rate_hz=200, stale_timeout=1.0,
                          initial=mid_limit_initial(owner_z, "panda")) as s:  # fmt: skip
            assert len(s.token) >= 32
            home = s.pose
            away = {"position": [home["position"][0] + 0.05, *home["position"][1:]],
                    "orientation": home["orientation"]}  # fmt: skip
            pub = intruder_z.declare_publisher(s.keys["target"])
            for seq, token in ((10**9, None), (10**9 + 1, "x" * 32), (10**9 + 2, s.token[:-1])):
                msg = {"seq": seq, "pose": away}
                if token is not None:
                    msg["token"] = token
                pub.put(msgpack.packb(msg))
            state = {"seq": 1, "joints": {"name": s.joint_names, "position": s.initial}}
            intruder_z.put(s.keys["state"], msgpack.packb(state))
            poll(lambda: (s.status or {}).get("rejected", 0) >= 4, 10, "the intruder's messages")
            assert "token" in s.status["last_error"]
            for kind, extra in (("update", {"action": "pause"}), ("update", {"params": {"tau": 1}}),
                                ("close", {})):  # fmt: skip
                for token in (None, "wrong" * 8):
                    req = {"v": 1, "session": s.sid, **extra}
                    if token:
                        req["token"] = token
                    r = intruder.ask(f"ik/v1/panda/svc/session/{kind}", req)
                    assert r["error_name"] == "INVALID_SESSION_TOKEN", r
            # the owner is unaffected: its own targets are followed, no intruder's ever was
            pause = threading.Event()
            for _ in range(200):  # 100 Hz for at most 2 s
                s.send_target(home)
                if ((s.last_ref or {}).get("pos_err") or 1.0) < 1e-4:
                    break
                pause.wait(0.01)
            refs = s.drain()
            assert refs[-1]["pos_err"] < 1e-4
            assert refs and all(r["target_seq"] is None or r["target_seq"] < 10**9 for r in refs)
            assert s.status["state"] in ("idle", "tracking") and not s.status["paused"]
            assert s.update({"tau": 0.1})["tau"]["position"] == 0.1  # the owner still can


def test_an_intruder_cannot_keep_a_dead_clients_session_alive(endpoint):
    with zenoh.open(zconf(endpoint)) as intruder_z:
        proc = subprocess.Popen([PY, "-c", OWNER, endpoint], stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout is not None
            sid, alive = proc.stdout.readline().split()
            base = f"ik/v1/panda/sess/{sid}"
            assert alive.startswith(f"{base}/alive/") and len(alive.rsplit("/", 1)[1]) == 32
            statuses: list[dict] = []
            sub = intruder_z.declare_subscriber(
                f"{base}/status",
                lambda smp: statuses.append(msgpack.unpackb(smp.payload.to_bytes())),
            )
            poll(lambda: any(m["state"] == "tracking" for m in statuses), 5, "tracking")
            # without the token the intruder can only guess the liveliness key
            fakes = [intruder_z.liveliness().declare_token(k)
                     for k in (f"{base}/alive", f"{base}/alive/{'0' * 32}")]  # fmt: skip
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5)
            poll(lambda: any(m["state"] == "closed" for m in statuses), 10, "closed")
            closed = next(m for m in statuses if m["state"] == "closed")
            assert closed["reason"] == "client_lost"
            for f in fakes:
                f.undeclare()
            sub.undeclare()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)


def test_the_token_is_unique_per_session(endpoint):
    with zenoh.open(zconf(endpoint)) as z:
        tokens = set()
        for _ in range(3):
            with open_session(z, "panda", initial=mid_limit_initial(z, "panda")) as s:
                tokens.add(s.token)
                assert s.keys["alive"].endswith(s.keys["alive"].rsplit("/", 1)[1])
        assert len(tokens) == 3
        assert np.all([len(t) == 32 for t in tokens])
