"""The ``[ros2]`` table: defaults, names, groups, controllers, and errors naming what is valid."""

from __future__ import annotations

import pytest

from ik_service.errors import InvalidOptions
from ik_service.ros2.config import Ros2Config
from ik_service.wire import main


def test_defaults_do_not_collide_with_move_group(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    cfg = Ros2Config.from_table(None)
    assert cfg.domain_id == 0
    assert cfg.service_name("compute_ik") == "/ik_service/compute_ik"
    assert cfg.service_name("compute_fk") == "/ik_service/compute_fk"
    assert cfg.group("panda", ["panda"]).model == "panda"  # a model id is a group
    assert cfg.group("panda_arm", ["panda"]) is None


def test_table_maps_groups_and_controllers(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ROS_DOMAIN_ID", "7")
    cfg = Ros2Config.from_table({
        "namespace": "/arm", "services": {"compute_ik": "/compute_ik"},
        "groups": {"panda_arm": {"model": "panda", "tip": "panda_hand"}},
        "controllers": {"fwd": {"kind": "forward", "joints": ["a", "b"]}, "jtc": {"kind": "jtc"}},
    })  # fmt: skip
    assert cfg.domain_id == 7
    assert cfg.service_name("compute_ik") == "/compute_ik"
    assert cfg.service_name("compute_fk") == "/arm/ik_service/compute_fk"
    assert cfg.group("panda_arm", []).tip == "panda_hand"
    assert cfg.controllers["fwd"].topic == "/fwd/commands"
    assert cfg.controllers["fwd"].joints == ("a", "b")
    assert cfg.controllers["jtc"].topic == "/jtc/joint_trajectory"


@pytest.mark.parametrize(
    ("table", "match"),
    [
        ({"domain": 1}, "unknown \\[ros2\\] keys \\['domain'\\]"),
        ({"domain_id": 300}, "domain_id must be an integer in \\[0, 232\\]"),
        ({"node_name": "a b"}, "not a ROS name"),
        ({"services": {"compute_ik": "/bad name"}}, "not a ROS name"),
        ({"groups": {"g": {"tip": "x"}}}, "ros2.groups.g needs a 'model'"),
        (
            {"controllers": {"c": {"kind": "velocity"}}},
            "kind must be one of \\['forward', 'jtc'\\]",
        ),
        ({"controllers": {"c": {"joints": []}}}, "non-empty list of joint names"),
    ],
)
def test_bad_tables_are_refused_with_what_is_valid(table: dict, match: str) -> None:
    with pytest.raises(InvalidOptions, match=match):
        Ros2Config.from_table(table)


def test_flag_enables_and_bad_table_exits_2(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "s.toml"
    cfg.write_text('[ros2]\ndomain_id = "zero"\n')
    assert main.main(["--ros2", "--service-config", str(cfg)]) == 2
    assert "domain_id" in capsys.readouterr().err
    args = main.parser().parse_args(["--service-config", str(cfg)])
    service_cfg, _ = main.build(args)
    assert main.ros2_config(args, service_cfg) is None  # present but not enabled: not read
