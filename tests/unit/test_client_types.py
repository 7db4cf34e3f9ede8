"""Client-side types, error mapping and zenoh flag handling (no service needed)."""

from __future__ import annotations

import argparse
import json
import math

import pytest
import zenoh
from ik_contract.zconfig import (
    DEFAULT_ENDPOINT,
    add_zenoh_arguments,
    options_from_args,
    zenoh_config,
)

import ik_client
from ik_client import errors
from ik_client.types import ModelInfo, Pose, SolveResult, as_joints, as_pose


def test_client_does_not_import_the_service() -> None:
    import subprocess
    import sys

    code = (
        "import sys, ik_client, ik_client.cli\n"
        "sys.exit(any(m.startswith('ik_service') for m in sys.modules))"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


def test_client_codes_match_the_service_table() -> None:
    from ik_service.wire.codes import Code

    assert errors.CODES == {c.name: int(c) for c in Code}


@pytest.mark.parametrize("name", sorted(errors.CODES))
def test_every_error_code_has_its_exception(name: str) -> None:
    code = errors.CODES[name]
    exc = errors.error_for({"error_code": code, "error_name": name, "message": "m"})
    assert isinstance(exc, errors.ServiceError) and exc.code == code and exc.name == name
    if name != "SUCCESS":
        assert type(exc) is not errors.ServiceError, f"{name} has no typed exception"


def test_solve_result_from_wire_and_raise_for_status() -> None:
    wire = ik_client_example("solve_reply.no_solution")
    r = SolveResult.from_wire(wire)
    assert not r.success and r.status == "no_solution" and len(r.positions) == 7
    assert set(r.solution) == set(wire["solution"]["name"])
    with pytest.raises(errors.NoSolutionError):
        r.raise_for_status()
    ok = SolveResult.from_wire(ik_client_example("solve_reply.single"))
    assert ok.raise_for_status() is ok and ok.position_residual < 1e-6


def ik_client_example(name: str) -> dict:
    import ik_contract

    return ik_contract.examples()[name]


def test_model_info_maps_null_limits_to_infinity() -> None:
    wire = ik_client_example("info_reply.panda")
    wire = {
        **wire,
        "joints": [{**wire["joints"][0], "lower": None, "upper": None}, *wire["joints"][1:]],
    }
    info = ModelInfo.from_wire(wire)
    assert info.joints[0].lower == -math.inf and info.joints[0].upper == math.inf
    assert info.dof == 7 and info.default_tip == "panda_hand_tcp"


def test_pose_and_joint_conversions() -> None:
    p = Pose((1, 2, 3), (0, 0, 0, 1))
    assert as_pose(p) == as_pose(((1, 2, 3), (0, 0, 0, 1))) == as_pose(p.to_wire())
    assert as_joints({"a": 1, "b": 2}) == {"name": ["a", "b"], "position": [1.0, 2.0]}
    assert as_joints([1, 2], ["a", "b"]) == {"name": ["a", "b"], "position": [1.0, 2.0]}
    with pytest.raises(ValueError, match="joint names"):
        as_joints([1, 2])


def parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    return p.parse_args(argv)


def test_zenoh_flags_defaults_and_overrides(tmp_path) -> None:
    o = options_from_args(parse(), default_mode="peer", default_listen=[DEFAULT_ENDPOINT])
    assert o.mode == "peer" and o.listen == [DEFAULT_ENDPOINT] and not o.multicast_scouting
    conf = zenoh_config(o)
    assert json.loads(conf.get_json("listen/endpoints")) == [DEFAULT_ENDPOINT]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    o = options_from_args(
        parse(
            "-m",
            "client",
            "-e",
            "tcp/127.0.0.1:1",
            "--multicast-scouting",
            "--cfg",
            "timestamping/enabled:true",
        ),
        default_mode="peer",
    )
    conf = zenoh_config(o)
    assert json.loads(conf.get_json("mode")) == "client" and json.loads(
        conf.get_json("connect/endpoints")
    ) == ["tcp/127.0.0.1:1"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is True
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", connect: { endpoints: ["tcp/127.0.0.1:9"] } }')
    o = options_from_args(
        parse("--config", str(f)), default_mode="client", default_connect=[DEFAULT_ENDPOINT]
    )
    assert o.mode is None and o.connect == []  # the file decides
    assert json.loads(zenoh_config(o).get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]
    with pytest.raises(ValueError, match="KEY:VALUE"):
        zenoh_config(options_from_args(parse("--cfg", "novalue"), default_mode="peer"))


def test_public_names_exist() -> None:
    for name in ik_client.__all__:
        assert hasattr(ik_client, name)
    assert isinstance(zenoh.Config(), zenoh.Config)
