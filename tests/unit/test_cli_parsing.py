"""The ``ik`` command without a service: help, version, validation, exit codes, JSON errors,
quaternion helpers, and the two distributions' metadata."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from ik_contract.zconfig import check_endpoint

import ik_client
from ik_client import cli, cliutil, errors
from ik_client.types import SolveResult, quat_from_rpy, quat_xyzw, rpy_from_quat

ROOT = Path(__file__).resolve().parents[2]
SUBCOMMANDS = ("models", "describe", "fk", "solve", "bench", "register", "unregister", "stream")


def ik(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "ik_client.cli", *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )


def test_help_lists_every_subcommand_trace_included_and_the_exit_codes() -> None:
    out = ik("--help")
    assert out.returncode == 0, out.stderr
    for name in (*SUBCOMMANDS, "trace"):
        assert f"    {name} " in out.stdout, name
    for line in ("0    success", "1    not solved", "2    usage or bad request", "3    no service",
                 "4    access denied", "130  interrupted"):  # fmt: skip
        assert line in out.stdout
    flat = " ".join(out.stdout.split())
    assert "x y z w" in flat and "(default without --config: tcp/127.0.0.1:7447)" in flat


def test_version_of_ik_and_ik_service() -> None:
    out = ik("--version")
    assert out.returncode == 0 and ik_client.__version__ in out.stdout
    svc = subprocess.run(
        [sys.executable, "-m", "ik_service.wire.main", "--version"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert svc.returncode == 0 and svc.stdout.startswith(f"ik-service {ik_client.__version__}")


def test_help_texts_show_defaults_and_the_quaternion_order() -> None:
    p = cli.parser()
    sub = next(a for a in p._actions if a.dest == "command").choices  # type: ignore[attr-defined]
    bench = sub["bench"].format_help()
    assert "(default: 200)" in bench and "(default: None)" not in bench
    stream = sub["stream"].format_help()
    assert "(default: 500.0)" in stream and "(default: 0.05)" in stream
    solve = " ".join(sub["solve"].format_help().split())
    assert "x y z w (the identity is 0 0 0 1)" in solve and "(default: xyzw)" in solve
    assert "x y z w" in " ".join(sub["fk"].format_help().split())
    for name in (*SUBCOMMANDS, "trace"):
        assert "(default: None)" not in sub[name].format_help(), name


@pytest.mark.parametrize(
    "args",
    [
        ["bench", "panda", "--n", "0"],
        ["bench", "panda", "--n", "-3"],
        ["solve", "panda", "--pos", "0", "0", "nan", "--quat", "0", "0", "0", "1"],
        ["solve", "panda", "--pos", "0", "0", "0"],  # no orientation
        [
            "solve",
            "panda",
            "--pos",
            "0",
            "0",
            "0",
            "--quat",
            "0",
            "0",
            "0",
            "1",
            "--rpy",
            "0",
            "0",
            "0",
        ],
        ["solve", "panda", "--pos", "0", "0", "0", "--rpy", "0", "0", "0", "--max-restarts", "-1"],
        ["solve", "panda", "--pos", "0", "0", "0", "--rpy", "0", "0", "0", "--seed-joint", "j1"],
        ["solve", "panda", "--pos", "0", "0", "0", "--rpy", "0", "0", "0", "--timeout-ms", "0"],
        ["stream", "panda", "--rate", "0"],
        ["trace", "panda", "*", "--duration", "0"],
        ["trace", "panda", "*", "--max-refs", "x"],
        ["--timeout", "0", "models"],
    ],
)
def test_bad_arguments_are_usage_errors_with_json_on_stdout(args: list[str]) -> None:
    out = ik(*args, "--json")
    assert out.returncode == 2, out
    assert "Traceback" not in out.stderr and "usage:" in out.stderr
    err = json.loads(out.stdout)
    assert err["error_name"] == "USAGE" and err["exit_code"] == 2 and err["message"]


def test_an_endpoint_without_protocol_is_a_usage_error_naming_the_fix() -> None:
    out = ik("--connect", "127.0.0.1:7447", "models", "--json")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    err = json.loads(out.stdout)
    assert err["error_name"] == "BAD_CONFIG" and "did you mean tcp/127.0.0.1:7447" in err["message"]
    assert len(out.stderr.strip().splitlines()) == 1


def test_no_router_in_client_mode_is_a_one_line_connect_error() -> None:
    with __import__("socket").socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = ik("--mode", "client", "--connect", f"tcp/127.0.0.1:{port}", "models", "--json")
    assert out.returncode == 3 and "Traceback" not in out.stderr
    err = json.loads(out.stdout)
    assert err["error_name"] == "CONNECT_FAILED" and "nothing accepts connections" in err["message"]
    assert len(out.stderr.strip().splitlines()) == 1


def test_ik_service_refuses_an_endpoint_without_protocol_in_one_line() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "ik_service.wire.main", "--listen", "127.0.0.1:7447"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "did you mean tcp/127.0.0.1:7447" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_client_api_raises_its_own_errors_never_zerror() -> None:
    with pytest.raises(errors.ConfigError, match="did you mean tcp/") as bad:
        ik_client.IKClient("127.0.0.1:7447").open()
    assert isinstance(bad.value, ValueError) and "\n" not in str(bad.value)
    with pytest.raises(errors.ConfigError, match="--cfg"):
        ik_client.IKClient(cfg=["nocolon"]).open()


@pytest.mark.parametrize(
    ("endpoint", "ok"),
    [
        ("tcp/127.0.0.1:7447", True),
        ("tls/router.local:7447", True),
        ("unixsock-stream//tmp/zenoh.sock", True),
        ("tcp/[::1]:7447", True),
        ("127.0.0.1:7447", False),
        ("localhost", False),
        ("tcp/", False),
        ("", False),
    ],
)
def test_check_endpoint(endpoint: str, ok: bool) -> None:
    if ok:
        assert check_endpoint(endpoint) == endpoint
    else:
        with pytest.raises(ValueError, match="<protocol>/<address>"):
            check_endpoint(endpoint)


def test_not_solved_errors_share_a_base() -> None:
    for name in ("NO_IK_SOLUTION", "TIMED_OUT"):
        exc = errors.error_for({"error_code": errors.CODES[name], "error_name": name})
        assert isinstance(exc, errors.NotSolvedError)
        r = SolveResult(code=errors.CODES[name], name=name, message="m")
        with pytest.raises(errors.NotSolvedError):
            r.raise_for_status()
    assert issubclass(errors.NoSolutionError, errors.NotSolvedError)
    assert issubclass(errors.SolveTimedOutError, errors.NotSolvedError)
    assert not issubclass(errors.InvalidTargetError, errors.NotSolvedError)


def _service_error(name: str) -> errors.ServiceError:
    return errors.error_for({"error_code": errors.CODES[name], "error_name": name, "message": "m"})


@pytest.mark.parametrize(
    ("exc", "code"),
    [
        (_service_error("NO_IK_SOLUTION"), 1),
        (_service_error("TIMED_OUT"), 1),
        (_service_error("INVALID_GROUP_NAME"), 2),
        (_service_error("INVALID_ROBOT_STATE"), 2),
        (_service_error("MODEL_READ_ONLY"), 2),
        (_service_error("BUSY"), 3),
        (_service_error("FAILURE"), 3),
        (errors.ConfigError("bad"), 2),
        (cliutil.UsageError("bad"), 2),
        (errors.NoServiceError("none"), 3),
        (errors.ServiceTimeoutError("slow"), 3),
        (errors.ConnectError("no"), 3),
        (errors.ProtocolError("bytes"), 3),
        (errors.AccessDeniedError("denied"), 4),
        (KeyboardInterrupt(), 130),
    ],
)
def test_exit_codes(exc: BaseException, code: int) -> None:
    assert cliutil.exit_code(exc) == code
    if not isinstance(exc, KeyboardInterrupt):
        out = cliutil.error_json(exc)
        assert out["exit_code"] == code and out["message"]
        json.dumps(out)


def test_json_output_is_valid_json_with_non_finite_numbers() -> None:
    text = json.dumps(cliutil._finite({"a": math.inf, "b": [math.nan, 1.0], "c": "x"}))
    assert json.loads(text) == {"a": None, "b": [None, 1.0], "c": "x"}


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-math.pi, math.pi),
    st.floats(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3),
    st.floats(-math.pi, math.pi),
)
def test_rpy_quaternion_is_pinocchios(roll: float, pitch: float, yaw: float) -> None:
    x, y, z, w = quat_from_rpy(roll, pitch, yaw)
    R = pin.Quaternion(w, x, y, z).toRotationMatrix()  # Eigen's constructor order: w x y z
    assert np.allclose(R, pin.rpy.rpyToMatrix(roll, pitch, yaw), atol=1e-12)
    back = rpy_from_quat((x, y, z, w))
    # the same rotation (angles themselves wrap at +-pi: yaw -pi comes back as +pi)
    assert np.allclose(pin.rpy.rpyToMatrix(*back), R, atol=1e-9)
    wrapped = np.angle(np.exp(1j * (np.array(back) - (roll, pitch, yaw))))
    assert np.allclose(wrapped, 0.0, atol=1e-6)


def test_quaternion_orders() -> None:
    assert quat_xyzw([1, 0, 0, 0]) == (1.0, 0.0, 0.0, 0.0)  # x y z w: a half turn about x
    assert quat_xyzw([1, 0, 0, 0], "wxyz") == (0.0, 0.0, 0.0, 1.0)  # the identity
    assert quat_from_rpy(math.pi, 0, 0) == pytest.approx((1, 0, 0, 0), abs=1e-15)
    with pytest.raises(ValueError, match="xyzw"):
        quat_xyzw([0, 0, 0, 1], "zyxw")


# -- the two distributions -----------------------------------------------------------------------

HEAVY = ("pin", "numba", "scipy", "rerun-sdk", "example-robot-data", "numpy")


def _name(requirement: str) -> str:
    return requirement.split(";")[0].split("[")[0].split("<")[0].split(">")[0].split("=")[0].strip()


def test_the_client_distribution_is_light_and_the_service_lists_its_dependencies() -> None:
    client = tomllib.loads((ROOT / "clients" / "pyproject.toml").read_text())["project"]
    service = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    deps = client["dependencies"]
    assert not {_name(d) for d in deps} & set(HEAVY), deps
    assert "rerun-sdk" in {_name(d) for d in client["optional-dependencies"]["trace"]}
    # the service distribution ships the client's packages, so it needs every client dependency
    assert set(deps) <= set(service["dependencies"]), set(deps) - set(service["dependencies"])
    assert client["scripts"]["ik"] == service["scripts"]["ik"] == "ik_client.cli:main"
    import ik_service

    assert service["version"] == ik_client.__version__ == ik_service.__version__
    assert isinstance(service["license"], str) and isinstance(client["license"], str)
