"""Streaming sessions end to end: the service process, client processes, real zenoh.

The service (``python -m ik_service.wire.main``, i.e. ``ik-service``) runs as its own process on a
free loopback port with multicast scouting off; clients are this test process or further
subprocesses (a killed client, the sample clients). The session-limit test runs a second service
with ``--max-sessions 3``.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import free_port, poll, zconf

from ik_client.session import SessionError, mid_limit_initial, open_session
from ik_service.models import load_preset
from ik_service.solver.types import pose_to_lists

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable


def wait_service(ep: str, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    """Poll the service's liveliness token (declared after its queryables)."""
    with zenoh.open(zconf(ep)) as z:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert proc.poll() is None, "service exited"
            if list(z.liveliness().get("ik/v1/alive/service/*", timeout=0.5)):
                return
            threading.Event().wait(0.1)
    raise AssertionError("service did not come up")


def start_service(cmd: list[str]):
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT)  # fmt: skip
    return proc


def stop_service(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


@pytest.fixture(scope="module")
def endpoint():
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = start_service(
        [PY, "-m", "ik_service.wire.main", "--listen", ep, "--models", "panda,ur5",
         "--workers", "1", "--no-multicast-scouting", "--no-data-dir"]
    )  # fmt: skip
    try:
        wait_service(ep, proc)
        yield ep
    finally:
        stop_service(proc)


@pytest.fixture(scope="module")
def small_endpoint():
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = start_service(
        [PY, "-m", "ik_service.wire.main", "--listen", ep, "--models", "ur5", "--workers", "1",
         "--no-data-dir", "--no-multicast-scouting", "--max-sessions", "3"]
    )  # fmt: skip
    try:
        wait_service(ep, proc)
        yield ep
    finally:
        stop_service(proc)


@pytest.fixture()
def z(endpoint):
    with zenoh.open(zconf(endpoint)) as session:
        yield session


@pytest.fixture(scope="module")
def panda():
    return load_preset("panda")


def start_pose(panda):
    q0 = panda.mid_values()
    q0[3] = -1.6
    return q0, panda.fk(q0)


def initial(panda, q0):
    return {"name": panda.joint_names, "position": q0.tolist()}


class Streamer:
    """Sends the same target at a fixed rate from a background thread (bounded in time)."""

    def __init__(self, session, pose, rate=100.0, duration=10.0) -> None:
        self.session, self.pose, self.period, self.duration = session, pose, 1 / rate, duration
        self.stop = threading.Event()
        self.last_sent = 0.0
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def run(self) -> None:
        end = time.monotonic() + self.duration
        while not self.stop.is_set() and time.monotonic() < end:
            self.session.send_target(self.pose)
            self.last_sent = time.monotonic()
            self.stop.wait(self.period)

    def halt(self) -> float:
        self.stop.set()
        self.thread.join(2)
        return self.last_sent


def lists(pose):
    p, o = pose_to_lists(pose)
    return {"position": p, "orientation": o}


def test_open_reply_and_keys(z, panda):
    q0, _ = start_pose(panda)
    with open_session(z, "panda", rate_hz=250, tau=0.1, initial=initial(panda, q0)) as s:
        assert s.keys["ref"] == f"ik/v1/panda/sess/{s.sid}/ref"
        assert s.params["rate_hz"] == 250 and s.params["tau"] == {
            "position": 0.1,
            "orientation": 0.1,
        }
        assert s.params["tip"] == "panda_hand_tcp"
        np.testing.assert_allclose(s.initial, q0)
        # publishers and subscribers exist before the reply: the first refs arrive without retry
        refs = list(s.refs(timeout=2.0, max_count=5))
        assert len(refs) == 5 and all(r["session"] == s.sid and r["state"] == "idle" for r in refs)
        np.testing.assert_allclose(refs[-1]["position"], q0)


def test_error_decays_at_tau(z, panda):
    tau, rate = 0.1, 500
    q0, pose0 = start_pose(panda)
    target = lists(pose0)
    dx, dz = 0.0004, -0.00032  # small: even the first step is within the acceleration limits
    target["position"][0] += dx
    target["position"][2] += dz
    with open_session(z, "panda", rate_hz=rate, tau=tau, damping=1e-6, stale_timeout=1.0,
                      initial=initial(panda, q0)) as s:  # fmt: skip
        st = Streamer(s, target, rate=50, duration=5)
        first = None
        got = {}
        for ref in s.refs(timeout=2.0, max_count=5000):
            if ref["state"] != "tracking":
                continue
            if first is None:
                first = ref
            k = ref["seq"] - first["seq"]
            got[k] = ref["pos_err"]
            if k >= 5 * tau * rate + 5:
                break
        st.halt()
    assert first is not None
    e0 = first["pos_err"]
    assert e0 == pytest.approx(math.hypot(dx, dz), rel=1e-3)
    one_tau = got[int(tau * rate)] / e0
    five_tau = got[int(5 * tau * rate)] / e0
    assert one_tau == pytest.approx(math.exp(-1), abs=0.03)
    assert five_tau < 0.01


def test_references_respect_limits_under_jumping_targets(z, panda):
    rng = np.random.default_rng(7)
    rate = 500
    mid = initial(panda, panda.mid_values())
    with open_session(z, "panda", rate_hz=rate, tau=0.01, velocity_scale=0.5,
                      limit_margin=0.05, max_acceleration=1e4, initial=mid) as s:  # fmt: skip
        lo = np.array(s.limits["lower"], dtype=float)
        hi = np.array(s.limits["upper"], dtype=float)
        vmax = np.array(s.limits["velocity"])
        amax = np.array(s.limits["acceleration"])
        np.testing.assert_allclose(vmax, panda.velocity * 0.5)
        np.testing.assert_allclose(lo, panda.lower + 0.05)
        np.testing.assert_allclose(amax, panda.acceleration)  # capped by the model's limits
        end = time.monotonic() + 2.0
        while time.monotonic() < end:  # a new far target every 0.25 s, re-sent at 50 Hz
            target = lists(panda.fk(panda.random_values(rng)))
            for _ in range(12):
                s.send_target(target)
                threading.Event().wait(0.02)
        refs = s.drain()
    tracking = [r for r in refs if r["state"] in ("tracking", "halting")]
    assert len(tracking) > 300
    prev = None
    saturated = 0
    for r in refs:
        q, dq = np.array(r["position"]), np.array(r["velocity"])
        assert np.all(np.abs(dq) <= vmax * (1 + 1e-9))
        assert np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9)
        if np.max(np.abs(dq) / vmax) > 0.999:
            saturated += 1
        if prev is not None and r["seq"] == prev["seq"] + 1:
            step = np.abs(q - np.array(prev["position"]))
            assert np.all(step <= vmax / rate * (1 + 1e-6))
            change = np.abs(dq - np.array(prev["velocity"]))
            assert np.all(change <= amax / rate * (1 + 1e-6) + 1e-12)
        prev = r
    assert saturated > 100  # far targets are approached at the velocity limits


def test_stale_target_halts_within_timeout_plus_halt_time(z, panda):
    stale, halt = 0.1, 0.2
    q0, pose0 = start_pose(panda)
    target = lists(pose0)
    target["position"][1] += 0.3  # far: moving at the limits when the stream stops
    with open_session(z, "panda", rate_hz=500, tau=0.05, stale_timeout=stale, halt_time=halt,
                      initial=initial(panda, q0)) as s:  # fmt: skip
        st = Streamer(s, target, rate=100, duration=5)
        poll(lambda: (s.status or {}).get("state") == "tracking", 10, "tracking")
        poll(lambda: s.last_ref and max(map(abs, s.last_ref["velocity"])) > 0.3, 10, "motion")
        last = st.halt()
        halted = s.wait_status(lambda m: m["state"] == "halted", 3)
        t_halted = time.monotonic()
        assert halted is not None and halted["reason"] == "halted"
        assert t_halted - last <= stale + halt + 0.1
        poll(lambda: s.last_ref["state"] == "halted", 10, "a halted reference")
        refs = s.drain()
        assert any(r["state"] == "halting" for r in refs)
        assert s.last_ref["velocity"] == [0.0] * 7
        q_hold = s.last_ref["position"]
        n = s.last_ref["seq"]
        poll(lambda: s.last_ref["seq"] > n + 20, 10, "more refs")
        assert s.last_ref["position"] == q_hold and s.last_ref["state"] == "halted"


KILLED_CLIENT = r"""
import json, sys, time, zenoh
from ik_client.session import mid_limit_initial, open_session
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
z = zenoh.open(conf)
s = open_session(z, "panda", rate_hz=200, stale_timeout=30.0, idle_timeout=600.0,
                 initial=mid_limit_initial(z, "panda"))
pose = s.pose
pose["position"][2] += 0.1
s.send_target(pose)
print(s.sid, flush=True)
for _ in range(6000):  # until killed (bounded: 60 s)
    s.send_target(pose)
    time.sleep(0.01)
"""


def test_killed_client_closes_its_session_within_2s(z, endpoint):
    proc = subprocess.Popen([PY, "-c", KILLED_CLIENT, endpoint], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        sid = proc.stdout.readline().strip()
        assert sid, "client did not open a session"
        statuses: list[dict] = []
        sub = z.declare_subscriber(
            f"ik/v1/panda/sess/{sid}/status",
            lambda smp: statuses.append(msgpack.unpackb(smp.payload.to_bytes())),
        )
        poll(lambda: any(m["state"] == "tracking" for m in statuses), 10, "tracking")
        os.kill(proc.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        proc.wait(5)
        poll(lambda: any(m["state"] == "closed" for m in statuses), 2.0, "closed within 2 s")
        elapsed = time.monotonic() - t_kill
        sub.undeclare()
        closed = next(m for m in statuses if m["state"] == "closed")
        assert closed["reason"] == "client_lost"
        assert elapsed < 2.0
        print(f"killed client -> session closed in {elapsed:.3f} s")
        with pytest.raises(SessionError) as err:
            from ik_client.session import request

            request(z, "ik/v1/panda/svc/session/close", {"v": 1, "session": sid})
        assert err.value.name == "UNKNOWN_SESSION"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def converged(s, tol=1e-4) -> bool:
    ref = s.last_ref or {}
    return (
        ref.get("state") == "tracking" and ref.get("pos_err") is not None and ref["pos_err"] < tol
    )


def test_two_sessions_do_not_interfere(z, panda):
    q0, pose0 = start_pose(panda)
    a_t, b_t = lists(pose0), lists(pose0)
    a_t["position"][0] += 0.03
    b_t["position"][2] += 0.03
    with (
        open_session(z, "panda", rate_hz=500, tau=0.05, initial=initial(panda, q0)) as a,
        open_session(z, "panda", rate_hz=250, tau=0.1, initial=initial(panda, q0)) as b,
    ):
        assert a.sid != b.sid
        sa, sb = Streamer(a, a_t, 100, 5), Streamer(b, b_t, 100, 5)
        for _ in range(3):
            b.send_raw(b"\x00not msgpack")
        poll(lambda: converged(a), 5, "a converged")
        poll(lambda: converged(b), 5, "b converged")
        qa, qb = np.array(a.last_ref["position"]), np.array(b.last_ref["position"])
        pa, pb = panda.fk(qa).translation, panda.fk(qb).translation
        np.testing.assert_allclose(pa, a_t["position"], atol=2e-4)
        np.testing.assert_allclose(pb, b_t["position"], atol=2e-4)
        refs_a, refs_b = a.drain(), b.drain()
        assert all(r["session"] == a.sid for r in refs_a)
        assert all(r["session"] == b.sid for r in refs_b)
        poll(lambda: (b.status or {}).get("rejected") == 3, 10, "b rejected count")
        poll(lambda: (a.status or {}).get("ticks", 0) > 0, 10, "a status")
        assert a.status["rejected"] == 0
        sa.halt()
        sb.halt()


def test_bad_targets_counted_and_ignored(z, panda):
    q0, pose0 = start_pose(panda)
    good = lists(pose0)
    good["position"][0] += 0.01
    with open_session(z, "panda", rate_hz=500, tau=0.05, initial=initial(panda, q0)) as s:
        st = Streamer(s, good, 100, 5)
        poll(lambda: (s.last_ref or {}).get("state") == "tracking", 10, "tracking")
        bad = [
            b"garbage",
            {"seq": 10**6},
            {"seq": 10**6 + 1, "pose": {"position": [0, 0], "orientation": [0, 0, 0, 1]}},
            {"seq": 10**6 + 2, "pose": {"position": [0, 0, 0], "orientation": [0, 0, 0, 0]}},
            {"seq": 10**6 + 3, "pose": {"position": [0, 0, 0], "orientation": [0, 0, 0, 3]}},
            {
                "seq": 10**6 + 4,
                "pose": {"position": [1e308 * 10, 0, 0], "orientation": [0, 0, 0, 1]},
            },
            [1, 2, 3],
        ]
        for msg in bad:  # maps get the session's token: they must fail for what they are
            s.send_raw(msg if isinstance(msg, bytes | dict) else msgpack.packb(msg))
        poll(lambda: (s.status or {}).get("rejected") == len(bad), 10, "rejected count")
        poll(lambda: s.last_ref["pos_err"] < 1e-4, 10, "converged on the good target")
        assert s.last_ref["state"] == "tracking"
        assert s.last_ref["target_seq"] < 10**6
        st.halt()


def test_huge_finite_targets_never_reach_the_references(z, panda):
    """A finite but huge position or twist is rejected; every reference stays finite."""
    q0, pose0 = start_pose(panda)
    good = lists(pose0)
    good["position"][0] += 0.01
    with open_session(z, "panda", rate_hz=500, tau=0.05, initial=initial(panda, q0)) as s:
        st = Streamer(s, good, 100, 5)
        poll(lambda: (s.last_ref or {}).get("state") == "tracking", 10, "tracking")
        o = good["orientation"]
        hostile = [
            {"seq": 10**6, "pose": {"position": [1e308, 0, 0], "orientation": o}},
            {"seq": 10**6 + 1, "pose": good, "twist": [1e308, 0, 0, 0, 0, 0]},
            {"seq": 10**6 + 2, "pose": good, "twist": [0, 0, 0, -1e300, 0, 0]},
        ]
        for msg in hostile:
            s.send_raw(msg)
        poll(lambda: (s.status or {}).get("rejected") == len(hostile), 10, "rejected count")
        refs = list(s.refs(timeout=1.0, max_count=200))
        assert len(refs) == 200
        for r in refs:
            assert all(math.isfinite(v) for v in r["position"] + r["velocity"]), r
        assert refs[-1]["state"] == "tracking" and refs[-1]["target_seq"] < 10**6
        poll(lambda: s.last_ref["pos_err"] < 1e-4, 10, "converged on the good target")
        st.halt()


def test_a_huge_seq_does_not_lock_the_session(z, panda):
    """seq 2^64-1 is accepted, but the owner's stream takes over once that target is stale."""
    q0, pose0 = start_pose(panda)
    good = lists(pose0)
    good["position"][0] += 0.01
    with open_session(
        z, "panda", rate_hz=500, tau=0.05, stale_timeout=0.1, initial=initial(panda, q0)
    ) as s:
        st = Streamer(s, good, 100, 10)
        poll(lambda: (s.last_ref or {}).get("state") == "tracking", 10, "tracking")
        s.send_raw({"seq": 2**64 - 1, "pose": good})
        poll(lambda: (s.last_ref or {}).get("target_seq") == 2**64 - 1, 10, "the huge seq used")
        poll(lambda: (s.last_ref or {}).get("target_seq", 2**64) < 10**6, 10, "the stream again")
        assert s.last_ref["state"] == "tracking"
        st.halt()


def test_update_pause_resume_and_errors(z, panda):
    q0, pose0 = start_pose(panda)
    with open_session(z, "panda", rate_hz=200, initial=initial(panda, q0)) as s:
        st = Streamer(s, lists(pose0), 100, 5)
        poll(lambda: (s.status or {}).get("state") == "tracking", 10, "tracking")
        s.pause()
        assert s.wait_status(lambda m: m["state"] == "halted" and m["paused"], 3)
        s.resume()
        assert s.wait_status(lambda m: m["state"] == "tracking", 3)
        eff = s.update({"rate_hz": 100, "tau": {"orientation": 0.2}})
        assert eff["rate_hz"] == 100 and eff["tau"] == {"position": 0.05, "orientation": 0.2}
        with pytest.raises(SessionError) as err:
            s.update({"rate_hz": 5000})
        assert err.value.name == "INVALID_OPTIONS" and "rate_hz" in err.value.message
        st.halt()
    for kwargs, name in [
        ({"rate_hz": 10}, "MALFORMED_REQUEST"),
        ({"tip": "nope"}, "INVALID_LINK_NAME"),
        ({"solver": "magic"}, "MALFORMED_REQUEST"),
        ({"initial": {"name": ["a"], "position": [0.0]}}, "INVALID_JOINT_NAME"),
        ({"bogus": 1}, "MALFORMED_REQUEST"),
    ]:
        with pytest.raises(SessionError) as err:
            open_session(z, "panda", **kwargs)
        assert err.value.name == name, (kwargs, err.value)
        assert err.value.message
    with pytest.raises(SessionError) as err:
        open_session(z, "nosuchmodel")
    assert err.value.name == "INVALID_GROUP_NAME" and "panda" in err.value.message


def test_resume_after_a_halt_ramps_the_velocity(z, panda):
    """Start and resume from rest toward a far target: no reference steps its velocity."""
    q0, pose0 = start_pose(panda)
    far = lists(pose0)
    far["position"][0] += 0.3
    with open_session(z, "panda", rate_hz=200, initial=initial(panda, q0)) as s:
        amax = np.array(s.limits["acceleration"], dtype=float)
        assert amax.shape == (7,) and np.all(amax > 0)
        st = Streamer(s, far, 100, 10)
        poll(lambda: (s.status or {}).get("state") == "tracking", 10, "tracking")
        s.pause()
        assert s.wait_status(lambda m: m["state"] == "halted" and m["paused"], 3)
        s.drain()
        s.resume()
        assert s.wait_status(lambda m: m["state"] == "tracking", 3)
        refs = [r for r in s.refs(timeout=2.0, max_count=100)]
        st.halt()
    assert len(refs) == 100
    dq = np.array([r["velocity"] for r in refs])
    seqs = np.array([r["seq"] for r in refs])
    gaps = np.diff(seqs)  # ticks between two refs seen here (DROP may lose some under load)
    assert np.all(gaps >= 1)
    steps = np.abs(np.diff(dq, axis=0))  # a gap of k ticks allows k steps of amax / rate
    assert np.all(steps <= gaps[:, None] * amax / 200 * (1 + 1e-9) + 1e-12), np.max(
        steps / gaps[:, None] * 200 / amax
    )
    assert np.abs(dq[-1]).max() > 0.2  # it did get going again


def test_session_limit(small_endpoint):
    opened = []
    with zenoh.open(zconf(small_endpoint)) as z:
        try:
            with pytest.raises(SessionError) as err:
                for _ in range(10):
                    opened.append(open_session(z, "ur5", rate_hz=50))
            assert err.value.name == "SESSION_LIMIT" and "3" in err.value.message
            assert len(opened) == 3
        finally:
            for s in opened:
                s.close()


def test_sample_clients_figure_eight_and_standin(endpoint):
    ex = ROOT / "clients" / "examples"
    fig = subprocess.Popen(
        [PY, str(ex / "stream_figure_eight.py"), "--connect", endpoint, "--duration", "3"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert fig.stdout is not None
        first = fig.stdout.readline()
        sid, token = first.split()[1], first.split()[-1]
        standin = subprocess.run(
            [PY, str(ex / "robot_standin.py"), "--connect", endpoint, "--session", sid,
             "--token", token, "--duration", "8"],
            capture_output=True, text=True, timeout=30,
        )  # fmt: skip
        out, _ = fig.communicate(timeout=30)
    finally:
        if fig.poll() is None:
            fig.kill()
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["refs_tracking"] > 500
    # The eight is 0.2 m wide: a mean error under 1 cm is tracking on any machine (a quiet one
    # gives about 0.1 mm; a loaded one lags the target stream and the tracker with it).
    assert summary["pos_err_mean_m"] < 0.01
    assert summary["rejected"] == 0
    assert standin.returncode == 0 and standin.stdout.strip(), standin.stderr
    stand = json.loads(standin.stdout.strip().splitlines()[-1])
    assert stand["refs"] > 500 and stand["states_sent"] > 50
    assert stand["session_closed"] is True


def test_measured_joints_resync_the_idle_reference(z, panda):
    q0, _ = start_pose(panda)
    measured = q0 + np.array([0.1, -0.05, 0.05, 0.1, 0.0, 0.05, -0.1])
    with open_session(z, "panda", rate_hz=200, initial=initial(panda, q0)) as s:
        poll(lambda: s.last_ref is not None, 10, "first ref")
        s.send_state(panda.joint_names, measured.tolist())
        poll(lambda: np.allclose(s.last_ref["position"], measured), 10, "resync to measured")
        assert s.last_ref["state"] == "idle"
        s.send_state(["nope"], [0.0])  # bad state message: counted, ignored
        poll(lambda: (s.status or {}).get("rejected") == 1, 10, "rejected state")
        assert np.allclose(s.last_ref["position"], measured)
        assert s.status["states"] == 1


def test_without_initial_the_first_reference_is_the_measured_joints(z, panda):
    q0, _ = start_pose(panda)
    measured = q0 + np.array([0.1, -0.05, 0.05, 0.1, 0.0, 0.05, -0.1])
    target = lists(panda.fk(measured))
    target["position"][2] += 0.02
    with open_session(z, "panda", rate_hz=200) as s:
        assert s.state == "waiting_for_state" and s.initial == [] and s.pose is None
        streamer = Streamer(s, target, 100, 20)  # targets before the robot's state: held back
        try:
            waiting = s.wait_status(lambda m: m["targets"] >= 5, 10)
            assert waiting is not None and waiting["state"] == "waiting_for_state"
            assert s.last_ref is None
            s.send_state(panda.joint_names, measured.tolist())
            status = s.wait_ready(10)
            assert status["state"] in ("idle", "tracking")
            poll(lambda: s.last_ref is not None, 10, "first ref")
            first = next(s.refs(timeout=10, max_count=1))
            assert first["position"] == measured.tolist() and first["state"] == "idle"
            poll(lambda: s.last_ref["state"] == "tracking", 10, "tracking from there")
        finally:
            streamer.halt()


def test_malformed_session_requests_get_clear_errors(z):
    from ik_client.session import request

    cases = [
        ("open", {"v": 2}, "UNSUPPORTED_VERSION"),
        ("open", {"v": 1, "rate_hz": "fast"}, "MALFORMED_REQUEST"),
        ("open", {"v": 1, "tau": {"position": -1}}, "MALFORMED_REQUEST"),
        ("open", {"v": 1, "tau": {"speed": 1}}, "MALFORMED_REQUEST"),
        ("open", {"v": 1, "initial": {"name": ["a"], "position": ["x"]}}, "MALFORMED_REQUEST"),
        ("open", {"v": 1, "initial": {"name": [], "position": []}}, "INVALID_ROBOT_STATE"),
        ("close", {"v": 1}, "MALFORMED_REQUEST"),
        ("close", {"v": 1, "session": "nosuch"}, "UNKNOWN_SESSION"),
        ("close", {"v": 1, "session": "BAD ID"}, "MALFORMED_REQUEST"),
        ("update", {"v": 1, "session": "nosuch", "params": {}}, "UNKNOWN_SESSION"),
        ("update", {"v": 1, "session": "x", "params": "fast"}, "MALFORMED_REQUEST"),
        ("update", {"v": 1, "session": "x", "action": "jump"}, "MALFORMED_REQUEST"),
    ]
    for kind, body, name in cases:
        with pytest.raises(SessionError) as err:
            request(z, f"ik/v1/panda/svc/session/{kind}", body)
        assert err.value.name == name, (kind, body, err.value)
        assert err.value.message
    # a non-map payload and undecodable bytes: answered, and the service still works
    for payload in (msgpack.packb([1, 2, 3]), b"\xc1\xff"):
        replies = list(z.get("ik/v1/panda/svc/session/open", payload=payload, timeout=5))
        assert len(replies) == 1
    with open_session(z, "panda", initial=mid_limit_initial(z, "panda")) as s:
        assert list(s.refs(timeout=10.0, max_count=1))


def test_forgotten_sessions_close_themselves(z):
    from ik_client.session import request

    # idle timeout: a session that never gets a target closes
    mid = mid_limit_initial(z, "panda")
    with open_session(z, "panda", rate_hz=100, idle_timeout=0.5, initial=mid) as s:
        closed = s.wait_status(lambda m: m["state"] == "closed", 10)
        assert closed is not None and closed["reason"] == "idle_timeout"
        elapsed = (closed["ticks"] + closed["overruns"]) / 100  # deadlines passed, at 100 Hz
        assert 0.5 - 0.02 <= elapsed <= 0.5 + 0.2
    # a session waiting for measured joints that never come closes, having published nothing
    with open_session(z, "panda", rate_hz=100, idle_timeout=0.5) as s:
        assert s.state == "waiting_for_state" and s.pose is None
        s.send_target({"position": [0.4, 0.1, 0.5], "orientation": [1, 0, 0, 0]})
        closed = s.wait_status(lambda m: m["state"] == "closed", 10)
        assert closed is not None and closed["reason"] == "no_state"
        assert s.last_ref is None
    # a client that never declares its liveliness token loses the session after the grace time
    reply = request(z, "ik/v1/panda/svc/session/open", {"v": 1, "liveliness_grace": 0.3})
    statuses: list[dict] = []
    sub = z.declare_subscriber(
        reply["keys"]["status"],
        lambda smp: statuses.append(msgpack.unpackb(smp.payload.to_bytes())),
    )
    try:
        poll(lambda: any(m["state"] == "closed" for m in statuses), 10, "closed without a token")
        assert next(m for m in statuses if m["state"] == "closed")["reason"] == "no_liveliness"
    finally:
        sub.undeclare()


def test_figure_eight_velocity_is_its_derivative():
    from ik_client.figure_eight import figure_eight

    h = 1e-6
    for ease in (0.0, 1.0):
        for t in (0.0, 0.3, 1.7, 3.9):
            p0, _ = figure_eight([0.5, 0.0, 0.4], 0.1, 4.0, t - h, ease)
            p1, _ = figure_eight([0.5, 0.0, 0.4], 0.1, 4.0, t + h, ease)
            _, v = figure_eight([0.5, 0.0, 0.4], 0.1, 4.0, t, ease)
            np.testing.assert_allclose(v, (np.array(p1) - np.array(p0)) / (2 * h), atol=1e-6)
    _, v0 = figure_eight([0.5, 0.0, 0.4], 0.1, 4.0, 0.0, 1.0)
    assert v0 == [0.0, 0.0, 0.0]  # an eased-in eight starts from rest


def readme_session_snippet() -> str:
    """The first Python block of the README's "Streaming sessions" section, as written."""
    section = (ROOT / "README.md").read_text().split("## Streaming sessions", 1)[1]
    return section.split("```python\n", 1)[1].split("```", 1)[0]


def test_readme_session_snippet_runs_as_written(endpoint):
    code = readme_session_snippet()
    assert "send_state" in code and "open_session" in code and "initial" not in code
    assert "tcp/127.0.0.1:7447" in code
    run = subprocess.run(
        [PY, "-c", code.replace("tcp/127.0.0.1:7447", endpoint)],
        capture_output=True, text=True, timeout=60, cwd=ROOT,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    state, err_mm, _, targets = run.stdout.split()
    assert state == "tracking" and float(err_mm) < 5.0 and int(targets) > 500
