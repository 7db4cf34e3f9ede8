"""A longer fuzz run against a real ik-service: counts of queries, replies, codes and references.

The same generators as the suite (``tests/integration/fuzzing.py``): random contract-shaped
msgpack, mutated schema examples, random bytes and fixed worst cases, on every query endpoint,
plus a fuzzed target/state stream into an open session. Every query must get exactly one reply
valid against its schema; every reference must be finite and within limits; the service must
serve afterwards. Prints a table and a JSON line.

    python bench/fuzz_bench.py --duration 120
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "integration"))

import fuzzing  # noqa: E402
import numpy as np  # noqa: E402
import zenoh  # noqa: E402
from conftest import Raw, Service, poll, zconf  # noqa: E402
from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from ik_client.session import mid_limit_initial, open_session  # noqa: E402

ENDPOINTS = {
    "info": "info_request.basic",
    "fk": "fk_request.panda",
    "solve": "solve_request.options",
    "register": "register_request.two_link",
    "session/open": "session_open_request.basic",
    "session/close": "session_close_request.basic",
    "session/update": "session_update_request.pause",
}
TARGET = {"position": [0.4, 0.1, 0.5], "orientation": [1.0, 0.0, 0.0, 0.0]}


@st.composite
def _query(draw: Any) -> tuple[str, bytes, str, list[tuple[str, Any, bool]]]:
    endpoint = draw(st.sampled_from(list(ENDPOINTS)))
    kind = draw(st.sampled_from(["values", "mutated", "bytes"]))
    if kind == "values":
        payload = fuzzing.pack(draw(fuzzing.values))
    elif kind == "mutated":
        payload = fuzzing.pack(draw(fuzzing.mutated(ENDPOINTS[endpoint])))
    else:
        payload = draw(st.binary(max_size=300))
    model = draw(st.sampled_from(["panda", "panda", "nosuch"]))
    stream = draw(
        st.lists(
            st.tuples(
                st.sampled_from(["target", "state"]),
                st.one_of(fuzzing.values, fuzzing.mutated("target.basic")),
                st.booleans(),
            ),
            min_size=3,
            max_size=3,
        )
    )
    return endpoint, payload, model, stream


def run(duration: float, tmp: Path) -> dict[str, Any]:
    svc = Service(tmp, "--models", "panda", "--workers", "1", "--max-timeout-ms", "30",
                  "--max-batch", "16", "--max-urdf-bytes", "20000", "--max-models", "4",
                  name="fuzz-bench").ready()  # fmt: skip
    counts: collections.Counter[str] = collections.Counter()
    codes: collections.Counter[str] = collections.Counter()
    problems: list[str] = []
    refs = {"seen": 0, "bad": 0}
    rss0 = _rss(svc.proc.pid)
    try:
        with zenoh.open(zconf(svc.endpoint)) as z:
            raw = Raw(z)
            with open_session(z, "panda", rate_hz=500, idle_timeout=3600,
                              initial=mid_limit_initial(z, "panda")) as s:  # fmt: skip
                lo, hi = (np.array(s.limits[k], dtype=float) for k in ("lower", "upper"))
                vmax = np.array(s.limits["velocity"], dtype=float)

                def watch(ref: dict[str, Any]) -> None:
                    refs["seen"] += 1
                    q, dq = np.array(ref["position"]), np.array(ref["velocity"])
                    ok = fuzzing.finite_reference(ref) and bool(
                        np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9)
                        and np.all(np.abs(dq) <= vmax * (1 + 1e-9))
                    )  # fmt: skip
                    refs["bad"] += not ok

                s.on_ref(watch)
                pubs = {k: z.declare_publisher(s.keys[k]) for k in ("target", "state")}
                end = time.monotonic() + duration
                pause = threading.Event()

                @settings(
                    max_examples=200,
                    deadline=None,
                    database=None,
                    phases=[Phase.generate],
                    suppress_health_check=list(HealthCheck),
                )
                @given(query=_query())
                def one(query: tuple[str, bytes, str, list[tuple[str, Any, bool]]]) -> None:
                    if time.monotonic() >= end:
                        return
                    endpoint, payload, model, stream = query
                    try:
                        replies = raw.replies(f"ik/v1/{model}/svc/{endpoint}", raw=payload,
                                              timeout=40.0)  # fmt: skip
                        body = fuzzing.check_reply(replies, endpoint)
                        codes[str(body["error_name"])] += 1
                        counts["replied"] += 1
                    except AssertionError as exc:
                        problems.append(f"{endpoint}: {exc}"[:300])
                    except Exception as exc:  # a schema violation or an undecodable reply
                        problems.append(f"{endpoint}: {type(exc).__name__}: {exc}"[:300])
                    counts["queries"] += 1
                    for key, msg, with_token in stream:  # and the session's streams
                        if isinstance(msg, dict) and with_token:
                            msg["token"] = s.token
                        pubs[key].put(fuzzing.pack(msg))
                        counts["stream_messages"] += 1
                    s.send_target(TARGET)
                    pause.wait(0.001)

                while time.monotonic() < end:  # runs of 200 fresh examples until the time is up
                    one()
                poll(lambda: s.status is not None, 3, "status")
                rejected = s.status["rejected"]
            r = raw.ask("ik/v1/panda/svc/solve", {"v": 1, "target": TARGET})
            serving = r["error_name"] == "SUCCESS"
        alive = svc.proc.poll() is None
        rss1 = _rss(svc.proc.pid)
    finally:
        svc.stop()
    return {
        "duration_s": duration,
        "queries": counts["queries"],
        "replied": counts["replied"],
        "problems": problems[:20],
        "n_problems": len(problems),
        "codes": dict(codes.most_common()),
        "stream_messages": counts["stream_messages"],
        "stream_rejected": rejected,
        "refs_seen": refs["seen"],
        "refs_bad": refs["bad"],
        "serving_after": serving,
        "service_alive": alive,
        "service_rss_mb": [rss0, rss1],
    }


def _rss(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        pass
    return float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--duration", type=float, default=120.0, help="[s]")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "fuzz")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    res = run(args.duration, args.out)
    print(f"{'queries':>10} {'replied':>10} {'problems':>9} {'stream msgs':>12} "
          f"{'rejected':>9} {'refs':>8} {'bad refs':>9} {'serving':>8}")  # fmt: skip
    print(f"{res['queries']:>10} {res['replied']:>10} {res['n_problems']:>9} "
          f"{res['stream_messages']:>12} {res['stream_rejected']:>9} {res['refs_seen']:>8} "
          f"{res['refs_bad']:>9} {res['serving_after']!s:>8}")  # fmt: skip
    print("codes:", res["codes"])
    for p in res["problems"]:
        print("PROBLEM", p)
    print(json.dumps(res))
    ok = res["n_problems"] == 0 and res["refs_bad"] == 0 and res["serving_after"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
