"""Hostile registrations against a real service: one clear error each, and everyone else served.

Two services: one with the default structural limits (hostile URDFs are refused by the checks
before anything is built), and one whose limits are raised so that the same URDFs reach the
capped child process that first builds a registered model (``ik_service.wire.builder``): there
Pinocchio crashes or runs out of its memory cap, and the service still answers and serves.
"""

from __future__ import annotations

import threading
from pathlib import Path

import msgpack
import pytest
import zenoh
from conftest import Raw, Service, poll, zconf
from tests.unit import urdf_hostile

pytestmark = pytest.mark.integration

TARGET = {"position": [0.4, 0.1, 0.5], "orientation": [1.0, 0.0, 0.0, 0.0]}


def start(tmp: Path, name: str, limits: str) -> Service:
    cfg = tmp / f"{name}.toml"
    cfg.write_text(f"[limits]\nmax_urdf_bytes = 4000000\n{limits}\n")
    svc = Service(tmp, "--models", "panda", "--workers", "1", "--service-config", str(cfg),
                  name=name)  # fmt: skip
    return svc


@pytest.fixture(scope="module")
def services(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hostile")
    strict = start(tmp, "strict", "")
    loose = start(
        tmp, "loose", "max_links = 20000\nmax_joints = 20000\nmax_depth = 100000\nmax_dof = 5000\n"
        "build_memory_mb = 1024"
    )  # fmt: skip
    try:
        yield {"strict": strict.ready(), "loose": loose.ready()}
    finally:
        for svc in (strict, loose):
            assert svc.stop() == 0, svc.text()[-2000:]


def register(raw: Raw, model: str, urdf: str, tip: str, timeout: float = 60.0) -> dict:
    return raw.ask(
        f"ik/v1/{model}/svc/register", {"v": 1, "urdf": urdf, "tip": tip}, timeout=timeout
    )


def solve_ok(raw: Raw) -> None:
    r = raw.ask("ik/v1/panda/svc/solve", {"v": 1, "target": TARGET})
    assert r["error_name"] == "SUCCESS", r


HOSTILE = {
    "fixed-star": (urdf_hostile.star(4000, "fixed"), "l0"),
    "fixed-chain": (urdf_hostile.chain(4000, "fixed"), "l3999"),
    "wide": (urdf_hostile.star(1000), "l0"),
    "long-chain": (urdf_hostile.chain(1000), "l999"),
}


@pytest.mark.parametrize("name", list(HOSTILE))
def test_hostile_urdfs_are_refused_by_the_checks(services, name):
    with zenoh.open(zconf(services["strict"].endpoint)) as z:
        raw = Raw(z)
        urdf, tip = HOSTILE[name]
        r = register(raw, name, urdf, tip)
        assert r["error_name"] == "TOO_LARGE" and "limit" in r["message"], r
        solve_ok(raw)
        assert name not in {m["model"] for m in infos(raw)}


def infos(raw: Raw) -> list[dict]:
    return [msgpack.unpackb(r.ok.payload.to_bytes()) for r in raw.replies("ik/v1/*/svc/info")]


def test_urdfs_past_the_checks_cost_the_builder_child_not_the_service(services):
    svc = services["loose"]
    with zenoh.open(zconf(svc.endpoint)) as z:
        raw = Raw(z)
        # A 4000-link chain crashes Pinocchio's recursive builder (stack); 1000 movable joints on
        # the tip's chain need more Pinocchio data than the cap: both fail in the capped child.
        # (1000 joints on one root with a tip on one of them are fine now: only the tip's chain
        # moves, the other 999 are locked.)
        for name in ("fixed-chain", "long-chain"):
            urdf, tip = HOSTILE[name]
            box: dict = {}
            done = threading.Event()

            def on_reply(reply, box=box, done=done):
                box["reply"] = msgpack.unpackb(reply.ok.payload.to_bytes())
                done.set()

            payload = msgpack.packb({"v": 1, "urdf": urdf, "tip": tip})
            z.get(f"ik/v1/{name}/svc/register", on_reply, payload=payload, timeout=60)
            answered_first = 0
            for _ in range(10):  # the service answers others while the registration is built
                solve_ok(raw)
                answered_first += not done.is_set()
            poll(done.is_set, 60, f"the reply to registering {name}")
            r = box["reply"]
            assert r["error_name"] == "INVALID_MODEL", r
            assert "build" in r["message"], r
            assert answered_first >= 1
        assert svc.proc.poll() is None
        solve_ok(raw)
        assert {m["model"] for m in infos(raw)} == {"panda"}


@pytest.mark.parametrize(
    ("override", "words"),
    [({"xyz": "1e308 0 0"}, "more than 1000 m"), ({"axis": "0 0 0"}, "is zero")],
)
def test_unusable_models_are_refused_at_registration(services, override, words):
    with zenoh.open(zconf(services["strict"].endpoint)) as z:
        raw = Raw(z)
        r = register(raw, "unusable", urdf_hostile.arm(**override), "tool")
        assert r["error_name"] == "INVALID_MODEL" and words in r["message"], r
        assert "joint 'j2'" in r["message"]
        r = raw.ask("ik/v1/unusable/svc/solve", {"v": 1, "target": TARGET})
        assert r["error_name"] == "INVALID_GROUP_NAME"  # never registered, not FAILURE
        solve_ok(raw)
