"""Fuzzing over the wire: every query endpoint and every session topic of a real service.

Random msgpack values shaped like the contract, schema examples with one field replaced or
deleted, extreme finite numbers and deep nesting (``fuzzing.py``). Every query must get exactly one
reply that is valid against its schema, no reference may ever be non-finite or out of limits, and
the service must still serve afterwards. Bounded: a few hundred queries in all (the longer run is
``bench/fuzz_bench.py``).
"""

from __future__ import annotations

import math
import threading

import fuzzing
import msgpack
import numpy as np
import pytest
import zenoh
from conftest import Raw, Service, poll, zconf
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ik_client.session import mid_limit_initial, open_session

pytestmark = pytest.mark.integration

FUZZ = settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
TARGET = {"position": [0.4, 0.1, 0.5], "orientation": [1.0, 0.0, 0.0, 0.0]}

EXAMPLES = {
    "info": "info_request.basic",
    "fk": "fk_request.panda",
    "solve": "solve_request.options",
    "register": "register_request.two_link",
    "session/open": "session_open_request.basic",
    "session/close": "session_close_request.basic",
    "session/update": "session_update_request.pause",
}


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    svc = Service(
        tmp_path_factory.mktemp("fuzz"),
        "--models", "panda", "--workers", "1", "--max-timeout-ms", "30", "--max-batch", "16",
        "--max-urdf-bytes", "20000", "--max-models", "4",
    )  # fmt: skip
    try:
        yield svc.ready()
    finally:
        assert svc.stop() == 0, svc.text()[-3000:]


@pytest.fixture(scope="module")
def raw(service):
    with zenoh.open(zconf(service.endpoint)) as z:
        poll(lambda: list(z.liveliness().get("ik/v1/alive/service/*", timeout=1.0)), 10, "token")
        yield Raw(z)


def ask(raw: Raw, endpoint: str, payload: bytes, model: str = "panda") -> dict:
    replies = raw.replies(f"ik/v1/{model}/svc/{endpoint}", raw=payload, timeout=40.0)
    return fuzzing.check_reply(replies, endpoint)


def still_serving(raw: Raw) -> None:
    r = raw.ask("ik/v1/panda/svc/solve", {"v": 1, "target": TARGET})
    assert r["error_name"] == "SUCCESS", r


@pytest.mark.parametrize("endpoint", list(EXAMPLES))
@FUZZ
@given(data=st.data())
def test_every_query_gets_one_valid_reply(raw, endpoint, data):
    msg = data.draw(st.one_of(fuzzing.values, fuzzing.mutated(EXAMPLES[endpoint])))
    model = data.draw(st.sampled_from(["panda", "panda", "panda", "nosuch", "fz-model"]))
    ask(raw, endpoint, fuzzing.pack(msg), model)


@FUZZ
@given(payload=st.binary(max_size=200), endpoint=st.sampled_from([*EXAMPLES, "nope", "solve/x"]))
def test_random_bytes_get_one_reply(raw, payload, endpoint):
    ask(raw, endpoint, payload)


@pytest.mark.parametrize(
    "payload",
    [
        fuzzing.deep(100_000),
        fuzzing.deep_map(100_000),
        fuzzing.pack({"v": 1, "target": {"position": [1e308, -1e308, 1e308],
                                         "orientation": [1e308, 0, 0, 1]}}),
        fuzzing.pack({"v": 1, "targets": [TARGET] * 17}),  # over max_batch
        fuzzing.pack({"v": 1, "target": TARGET, "seed": {"name": ["x"] * 256,
                                                         "position": [1e308] * 256}}),
        b"\xdb\xff\xff\xff\xff",  # a str claiming 4 GiB
        b"\xdd\x7f\xff\xff\xff",  # an array claiming 2^31 items
        fuzzing.pack({"v": 1, "target": TARGET, "timeout_ms": 1e308, "max_restarts": 2**64 - 1}),
        b"\xc0",  # msgpack nil: decodes to None, which is not a request
    ],
    ids=["deep-array", "deep-map", "huge-target", "big-batch", "huge-seed", "fake-str",
         "fake-array", "huge-budget", "nil"],
)  # fmt: skip
def test_worst_cases_get_one_reply_and_the_service_serves(raw, payload):
    for endpoint in ("solve", "fk", "session/open"):
        ask(raw, endpoint, payload)
    still_serving(raw)


def test_an_oversized_payload_is_refused(raw):
    r = ask(raw, "solve", b"\xc4" + b"x" * 100 + b"\x00" * (17 * 1024 * 1024))
    assert r["error_name"] in ("TOO_LARGE", "MALFORMED_REQUEST"), r
    still_serving(raw)


def stream_messages(token: str):
    """Target and state messages: random, mutated valid ones (with the token), extreme numbers."""
    valid_target = {"seq": 1, "token": token, "pose": TARGET}
    extreme = st.builds(
        lambda p, q, tw, seq: {"seq": seq, "token": token, "pose": {"position": p,
                                                                   "orientation": q},
                               "twist": tw},
        st.lists(st.sampled_from(fuzzing.EXTREME_FLOATS) | st.floats(-3, 3), min_size=3,
                 max_size=3),
        st.lists(st.sampled_from(fuzzing.EXTREME_FLOATS) | st.floats(-1, 1), min_size=4,
                 max_size=4),
        st.lists(st.sampled_from(fuzzing.EXTREME_FLOATS) | st.floats(-1, 1), min_size=6,
                 max_size=6),
        st.sampled_from(fuzzing.EXTREME_INTS) | st.integers(0, 10**6),
    )  # fmt: skip

    @st.composite
    def mutated_with_token(draw):
        msg = dict(valid_target)
        key = draw(st.sampled_from(["seq", "pose", "twist", "token", "stamp_ns"]))
        msg[key] = draw(fuzzing.values)
        return msg

    return st.tuples(
        st.sampled_from(["target", "target", "state"]),
        st.one_of(fuzzing.values, extreme, mutated_with_token()),
    )


def test_session_topics_never_publish_a_bad_reference(raw, service):
    with zenoh.open(zconf(service.endpoint)) as z:
        initial = mid_limit_initial(z, "panda")
        with open_session(z, "panda", rate_hz=500, idle_timeout=600, queue_size=200_000,
                          initial=initial) as s:  # fmt: skip
            lo = np.array(s.limits["lower"], dtype=float)
            hi = np.array(s.limits["upper"], dtype=float)
            vmax = np.array(s.limits["velocity"], dtype=float)
            bad: list[dict] = []

            def watch(ref: dict) -> None:
                q, dq = np.array(ref["position"]), np.array(ref["velocity"])
                ok = fuzzing.finite_reference(ref) and np.all(q >= lo - 1e-9)
                if not (ok and np.all(q <= hi + 1e-9) and np.all(np.abs(dq) <= vmax * (1 + 1e-9))):
                    bad.append(ref)

            s.on_ref(watch)
            pubs = {k: z.declare_publisher(s.keys[k]) for k in ("target", "state")}
            pause = threading.Event()

            @settings(
                max_examples=60,
                deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
            )
            @given(batch=st.lists(stream_messages(s.token), min_size=1, max_size=15))
            def fuzz(batch):
                for key, msg in batch:
                    pubs[key].put(fuzzing.pack(msg))
                    s.send_target({"position": [0.45, 0.05, 0.45], "orientation": [1, 0, 0, 0]})
                    pause.wait(0.002)
                assert not bad, bad[:3]  # fmt: skip

            fuzz()
            poll(lambda: s.status is not None and s.status["ticks"] > 0, 10, "a status")
            assert s.status["state"] in ("idle", "tracking", "halting", "halted"), s.status
            assert s.status["rejected"] > 0
            assert not bad, bad[:3]
            refs = s.drain()
            assert refs and all(math.isfinite(r["pos_err"] or 0.0) for r in refs)
    still_serving(raw)
    assert service.proc.poll() is None
    info = ask(raw, "info", msgpack.packb({"v": 1}))
    assert info["error_name"] == "SUCCESS"


def test_the_fuzz_benchmark_runs(tmp_path):
    """bench/fuzz_bench.py, for a few seconds: it must not rot."""
    import subprocess
    import sys
    from pathlib import Path

    bench = Path(__file__).resolve().parents[2] / "bench" / "fuzz_bench.py"
    done = subprocess.run(
        [sys.executable, str(bench), "--duration", "3", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    import json

    res = json.loads(done.stdout.strip().splitlines()[-1])
    assert res["queries"] == res["replied"] > 0 and res["refs_bad"] == 0
