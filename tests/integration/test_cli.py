"""The ``ik`` command and the light ``ik-client`` distribution against a real service on loopback.

Every CLI test runs real ``ik`` subprocesses. The light client is built from ``clients/`` into a
fresh virtual environment once per module (pip's cache keeps it short); that venv's own ``ik``
then solves, streams and describes.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import venv
from collections.abc import Iterator
from pathlib import Path

import ik_contract
import pytest
from conftest import PY, ROOT, Raw, Service

import ik_client
from ik_client import IKClient, NoSolutionError, NotSolvedError, SolveTimedOutError

pytestmark = pytest.mark.integration

FAR = ([3.0, 0.0, 0.5], [1.0, 0.0, 0.0, 0.0])
"""A target out of panda's reach."""

README = (ROOT / "README.md").read_text()


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    """One service for the module: the README's models (panda, ur5, so100), 2 workers."""
    svc = Service(tmp_path_factory.mktemp("cli"), "--models", "panda,ur5,so100", "--workers", "2",
                  "--max-timeout-ms", "3000")  # fmt: skip
    try:
        yield svc.ready()
    finally:
        rc = svc.stop()
    assert rc == 0, f"ik-service did not stop cleanly (rc {rc}):\n{svc.text()[-3000:]}"


def run(cmd: list[str], timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def ik(service: Service, *args: str) -> subprocess.CompletedProcess[str]:
    """``ik`` (this environment's) with the service's endpoint before the subcommand."""
    return run([PY, "-m", "ik_client.cli", "--connect", service.endpoint, *args])


def solve_json(service: Service, *args: str) -> tuple[int, dict]:
    out = ik(service, "solve", "panda", *args, "--json")
    assert "Traceback" not in out.stderr, out.stderr
    return out.returncode, json.loads(out.stdout)


# -- the README's commands, as written -----------------------------------------------------------


def readme_ik_commands() -> list[list[str]]:
    """The README's ``ik`` lines that run against a service as written (no placeholders)."""
    out = []
    for line in README.splitlines():
        words = line.split("#", 1)[0].split()
        if words[:1] not in (["ik"], [".venv/bin/ik"]) or len(words) < 2:
            continue
        if any(c in line for c in "[<") or words[1] in ("trace", "register", "unregister"):
            continue  # placeholders, files or a running viewer
        if "--config" in words or "--connect" in words:
            continue  # the secure and router sections (test_secure.py runs the former)
        out.append(words[1:])
    return out


def test_readme_states_the_quaternion_order_next_to_the_first_command() -> None:
    first = README.index(".venv/bin/ik solve panda")
    assert "x y z w" in README[first : first + 600]


def test_readme_ik_commands_run_as_written(service: Service) -> None:
    commands = readme_ik_commands()
    assert "solve panda --pos 0.4 0.1 0.5 --quat 1 0 0 0".split() in commands
    assert len(commands) >= 6 and any("--weights" in c for c in commands)
    for words in commands:
        out = ik(service, *words)
        assert out.returncode == 0, (words, out.stdout, out.stderr)
        if words[0] == "solve":
            assert out.stdout.startswith("SUCCESS"), (words, out.stdout)


# -- solve flags ---------------------------------------------------------------------------------


def test_rpy_and_both_quaternion_orders_give_the_same_target(service: Service) -> None:
    pos = ["--pos", "0.4", "0.1", "0.5", "--rng-seed", "1"]
    rc1, a = solve_json(service, *pos, "--quat", "1", "0", "0", "0")
    rc2, b = solve_json(service, *pos, "--quat", "0", "1", "0", "0", "--quat-order", "wxyz")
    rc3, c = solve_json(service, *pos, "--rpy", str(math.pi), "0", "0")
    assert rc1 == rc2 == rc3 == 0
    assert a["solution"] == b["solution"]
    assert c["error_name"] == "SUCCESS"
    with IKClient(service.endpoint) as client:  # the solutions reach the same pose
        fa = client.fk("panda", a["solution"]["position"]).pose
        fc = client.fk("panda", c["solution"]["position"]).pose
    dot = abs(sum(x * y for x, y in zip(fa.orientation, fc.orientation, strict=True)))
    assert dot == pytest.approx(1.0, abs=1e-6) and fa.orientation[0] == pytest.approx(1, abs=1e-4)


def test_seed_by_joint_name_weights_and_max_restarts(service: Service) -> None:
    rc, r = solve_json(
        service, "--pos", "0.4", "0.1", "0.5", "--quat", "1", "0", "0", "0",
        "--seed-joint", "panda_joint4=-2.0", "panda_joint6=1.6", "--max-restarts", "0",
    )  # fmt: skip
    assert rc == 0 and r["restarts"] == 0
    # position only: an orientation no panda pose has at that point is ignored
    rc, r = solve_json(service, "--pos", "0.4", "0.1", "0.5", "--rpy", "0", "0", "0",
                       "--weights", "1", "0", "--timeout-ms", "200")  # fmt: skip
    assert rc == 0 and r["residual"]["position"] < 1e-4
    out = ik(service, "solve", "panda", "--pos", "0.4", "0.1", "0.5", "--rpy", "0", "0", "0",
             "--seed-joint", "elbow=1", "--json")  # fmt: skip
    assert out.returncode == 2 and "panda_joint1" in json.loads(out.stdout)["message"]


def test_not_solved_exits_1_with_the_approximation_and_bad_requests_exit_2(
    service: Service,
) -> None:
    far = ["--pos", "3", "0", "0.5", "--quat", "1", "0", "0", "0"]
    rc, r = solve_json(service, *far, "--max-restarts", "2", "--timeout-ms", "3000")
    assert rc == 1 and r["error_name"] == "NO_IK_SOLUTION" and r["status"] == "no_solution"
    assert r["restarts"] == 2 and len(r["solution"]["position"]) == 7
    rc, r = solve_json(service, *far, "--timeout-ms", "20")
    assert rc == 1 and r["error_name"] == "TIMED_OUT" and r["status"] == "timed_out"
    table = ik(service, "solve", "panda", *far, "--max-restarts", "1", "--timeout-ms", "3000")
    assert table.returncode == 1 and "NO_IK_SOLUTION" in table.stdout
    assert "orientation x y z w 1 0 0 0" in table.stdout
    for args in (
        ["solve", "nope", "--pos", "0", "0", "0", "--quat", "0", "0", "0", "1"],
        ["solve", "panda", "--pos", "0.4", "0", "0.5", "--quat", "0", "0", "0", "2"],
        ["fk", "panda", "--q", "0"],
        ["unregister", "panda"],
    ):
        out = ik(service, *args, "--json")
        err = json.loads(out.stdout)
        assert out.returncode == 2 and err["exit_code"] == 2, (args, out)
        assert err["error_code"] < 0 and err["error_name"] in out.stderr


# -- the documented no_solution / timed_out rule, in-process first pass and workers -------------


def test_no_solution_once_every_start_was_tried_timed_out_when_the_budget_ends(
    service: Service,
) -> None:
    with IKClient(service.endpoint) as client:
        for restarts in (0, 3, 6):  # within the first pass
            r = client.solve("panda", *FAR, max_restarts=restarts, timeout_ms=3000)
            assert (r.status, r.restarts) == ("no_solution", restarts)
        for restarts in (7, 40):  # the first pass, then a worker resuming
            r = client.solve("panda", *FAR, max_restarts=restarts, timeout_ms=3000)
            assert (r.status, r.restarts) == ("no_solution", restarts)
        d = client.solve("panda", *FAR, max_restarts=20, timeout_ms=3000, mode="distance")
        assert (d.status, d.restarts) == ("no_solution", 20)
        batch = client.solve_batch("panda", [FAR] * 3, max_restarts=4, timeout_ms=3000)
        assert [(x.status, x.restarts) for x in batch] == [("no_solution", 4)] * 3
        t = client.solve("panda", *FAR, timeout_ms=20)  # 10 000 restarts cannot fit in 20 ms
        assert t.status == "timed_out" and 0 < t.restarts < 10_000
        with pytest.raises(NoSolutionError) as ns:
            client.solve("panda", *FAR, max_restarts=0, timeout_ms=3000).raise_for_status()
        with pytest.raises(SolveTimedOutError) as to:
            t.raise_for_status()
        assert isinstance(ns.value, NotSolvedError) and isinstance(to.value, NotSolvedError)


# -- JSON output, describe, stream, bench, trace, Ctrl-C -----------------------------------------


def test_describe_json_keeps_every_field_of_the_info_reply(service: Service, raw: Raw) -> None:
    reply = raw.ask("ik/v1/panda/svc/info", {"v": 1})
    ik_contract.validator("info_reply")(reply)
    assert reply["service_version"] == ik_client.__version__
    out = ik(service, "describe", "panda", "--json")
    assert out.returncode == 0, out.stderr
    described = json.loads(out.stdout)
    envelope = {"v", "request_id", "error_code", "error_name", "message"}
    assert set(described) == set(reply) - envelope
    assert described["joints"] == reply["joints"] and described["service_version"]
    table = ik(service, "describe", "panda")
    assert f"ik-service {ik_client.__version__}" in table.stdout
    models = json.loads(ik(service, "models", "--json").stdout)
    assert {m["model"] for m in models} == {"panda", "ur5", "so100"}
    assert all(m["service_version"] == ik_client.__version__ for m in models)


def test_stream_json_prints_only_the_summary(service: Service) -> None:
    out = ik(service, "stream", "panda", "--duration", "1", "--json")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 1, out.stdout
    summary = json.loads(lines[0])
    assert summary["targets_sent"] > 0 and summary["session"]


def test_bench_writes_no_progress_bar_when_stderr_is_not_a_terminal(service: Service) -> None:
    out = ik(service, "bench", "panda", "--n", "5")
    assert out.returncode == 0 and out.stderr == "", out.stderr
    assert "5 solves" in out.stdout
    out = ik(service, "bench", "panda", "--n", "5", "--json")
    assert out.returncode == 0 and json.loads(out.stdout)["n"] == 5


def test_trace_takes_the_global_flags_before_it(service: Service, tmp_path: Path) -> None:
    rrd = tmp_path / "refs.rrd"
    out = ik(service, "trace", "panda", "*", "--duration", "0.5", "--save", str(rrd))
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1])["file"] == str(rrd)


def test_ctrl_c_ends_quietly_with_130(service: Service) -> None:
    proc = subprocess.Popen(
        [PY, "-m", "ik_client.cli", "--connect", service.endpoint, "stream", "panda",
         "--duration", "60"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        # A shell without job control starts background jobs with SIGINT ignored, and Python then
        # installs no handler: give the child the default disposition, as a terminal user has.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()  # the session line: the stream runs
        assert first.startswith("session "), first
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130 and "Traceback" not in err, err


# -- the light client, installed into a fresh venv ------------------------------------------------

ABSENT = ("pin", "numba", "scipy", "rerun-sdk", "numpy", "example-robot-data", "ik-service")


@pytest.fixture(scope="module")
def light(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A fresh venv with only the README's ``pip install ./clients`` (its bin/ folder)."""
    assert "\npip install ./clients\n" in README  # the one command the README gives
    env_dir = tmp_path_factory.mktemp("light") / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    out = run(
        [
            str(env_dir / "bin" / "python"),
            "-m",
            "pip",
            "install",
            "--verbose",
            "--disable-pip-version-check",
            "./clients",
        ],
        timeout=600,
    )  # fmt: skip (cwd ROOT)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert not WARNINGS & set((out.stdout + out.stderr).split()), "setuptools warned"
    yield env_dir / "bin"


WARNINGS = {"BuildBackendWarning:", "SetuptoolsDeprecationWarning:", "SetuptoolsWarning:"}
"""How setuptools' warnings start (the build backend's output, shown by ``pip --verbose``)."""


def test_the_service_distribution_builds_without_setuptools_warnings(tmp_path: Path) -> None:
    out = run([PY, "-m", "pip", "wheel", "--verbose", "--no-deps", "--disable-pip-version-check",
               "--wheel-dir", str(tmp_path), str(ROOT)], timeout=600)  # fmt: skip
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    text = out.stdout + out.stderr
    assert not WARNINGS & set(text.split()), [ln for ln in text.splitlines() if "Warning:" in ln]


def _size_mb(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6


def test_light_client_installs_small_without_the_service_stack(light: Path) -> None:
    listed = run([str(light / "python"), "-m", "pip", "list", "--format", "json"])
    names = {p["name"].lower() for p in json.loads(listed.stdout)}
    assert {"ik-client", "eclipse-zenoh", "msgpack"} <= names
    assert not names & set(ABSENT), names & set(ABSENT)
    assert _size_mb(light.parent) < 150
    version = run([str(light / "ik"), "--version"])
    assert version.returncode == 0 and ik_client.__version__ in version.stdout


def test_light_client_solves_streams_and_describes(light: Path, service: Service) -> None:
    ep = ["--connect", service.endpoint]
    cwd = light.parent  # not the repository: only the installed packages are importable
    solve = subprocess.run(
        [str(light / "ik"), *ep, "solve", "panda", "--pos", "0.4", "0.1", "0.5",
         "--quat", "1", "0", "0", "0", "--json"],
        cwd=cwd, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert solve.returncode == 0, solve.stderr
    assert json.loads(solve.stdout)["error_name"] == "SUCCESS"
    describe = subprocess.run([str(light / "ik"), *ep, "describe", "ur5", "--json"],
                              cwd=cwd, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert describe.returncode == 0 and len(json.loads(describe.stdout)["joints"]) == 6
    stream = subprocess.run(
        [str(light / "ik"), *ep, "stream", "panda", "--duration", "1", "--json"],
        cwd=cwd, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert stream.returncode == 0, stream.stderr
    assert json.loads(stream.stdout)["targets_sent"] > 0
    trace = subprocess.run([str(light / "ik"), *ep, "trace", "panda", "*"],
                           cwd=cwd, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert trace.returncode == 2 and "ik-client[trace]" in trace.stderr
    assert "Traceback" not in trace.stderr
