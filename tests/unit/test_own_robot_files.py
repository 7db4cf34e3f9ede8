"""Own robots from files: URDF and xacro reading, [[models]] tables, --urdf flags, SRDF."""

from __future__ import annotations

import builtins
import shutil
from pathlib import Path
from typing import Any

import pytest
from ik_contract.robotfile import DescriptionError, model_id_of, read_description

from ik_service.errors import InvalidModel, InvalidOptions, TooLarge
from ik_service.models import model_from_urdf, robots_dir
from ik_service.wire.config import Limits, load_toml
from ik_service.wire.main import build, parser
from ik_service.wire.model_files import registration_of

ARM_XACRO = """<?xml version="1.0"?>
<robot name="my_arm" xmlns:xacro="http://www.ros.org/wiki/xacro">
  <xacro:property name="length" value="0.3"/>
  <xacro:macro name="segment" params="n parent">
    <link name="link${n}">
      <visual><geometry><mesh filename="meshes/link.stl"/></geometry></visual>
    </link>
    <joint name="joint${n}" type="revolute">
      <parent link="${parent}"/><child link="link${n}"/>
      <origin xyz="0 0 ${length}"/><axis xyz="0 ${n % 2} ${(n + 1) % 2}"/>
      <limit lower="-2.5" upper="2.5" effort="10" velocity="2"/>
    </joint>
  </xacro:macro>
  <link name="base"/>
  <xacro:segment n="1" parent="base"/>
  <xacro:segment n="2" parent="link1"/>
  <xacro:segment n="3" parent="link2"/>
  <link name="tool"/>
  <joint name="tool_joint" type="fixed">
    <parent link="link3"/><child link="tool"/><origin xyz="0 0 ${length / 2}"/>
  </joint>
</robot>
"""


def write_arm(folder: Path) -> Path:
    """The xacro arm above, with the mesh its visuals name (relative to the file)."""
    (folder / "meshes").mkdir(parents=True, exist_ok=True)
    (folder / "meshes" / "link.stl").write_bytes(b"solid empty\nendsolid empty\n")
    path = folder / "my_arm.urdf.xacro"
    path.write_text(ARM_XACRO)
    return path


def test_a_xacro_file_is_expanded_with_absolute_mesh_names(tmp_path: Path) -> None:
    text = read_description(write_arm(tmp_path))
    assert "xacro:" not in text and "${" not in text
    assert f'filename="{tmp_path / "meshes" / "link.stl"}"' in text
    robot = model_from_urdf("my_arm", text, "tool")
    assert robot.joint_names == ["joint1", "joint2", "joint3"]
    assert robot.fk(robot.mid_values(), "tool").translation[2] == pytest.approx(0.3 * 3 + 0.15)


def test_a_real_xacro_of_example_robot_data_expands() -> None:
    path = robots_dir() / "hector_description/robots/quadrotor_base.urdf.xacro"
    assert "<robot" in read_description(path)


def test_package_uris_resolve_in_the_package_dirs(tmp_path: Path) -> None:
    src = robots_dir() / "kinova_description/robots/kinova.urdf"
    copy = tmp_path / "kinova.urdf"
    shutil.copy(src, copy)
    share = robots_dir().parent.parent  # holds example-robot-data/robots/...
    text = read_description(copy, package_dirs=[share])
    assert "package://" not in text
    assert f'filename="{robots_dir() / "kinova_description/meshes/base.dae"}"' in text
    assert "package://example-robot-data/" in read_description(copy)  # nowhere to resolve


def test_unreadable_files_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(DescriptionError, match="no such file"):
        read_description(tmp_path / "missing.urdf")
    latin = tmp_path / "latin.urdf"
    latin.write_bytes("<robot name='caf\xe9'/>".encode("latin-1"))
    with pytest.raises(DescriptionError, match="not UTF-8"):
        read_description(latin)
    with pytest.raises(DescriptionError, match="over the limit of 100") as info:
        read_description(write_arm(tmp_path), max_bytes=100)
    assert info.value.limit == 100


def test_xacro_missing_names_the_fix(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real = builtins.__import__

    def no_xacro(name: str, *args: Any, **kwargs: Any) -> Any:
        if name == "xacro" or name.startswith("xacro."):
            raise ImportError(name)
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_xacro)
    with pytest.raises(DescriptionError, match="pip install xacro"):
        read_description(write_arm(tmp_path))


def test_model_ids_of_file_names() -> None:
    assert model_id_of("/x/My-Arm.urdf.xacro") == "my-arm"
    assert model_id_of("tiago dual.urdf") == "tiago_dual"


def test_models_tables_of_the_toml(tmp_path: Path) -> None:
    write_arm(tmp_path / "robots")
    kinova = robots_dir() / "kinova_description"
    (tmp_path / "service.toml").write_text(
        f"""
[limits]
measured_tolerance = 0.001

[[models]]
urdf = "robots/my_arm.urdf.xacro"
tip = "tool"
lock = ["joint3"]

[[models]]
id = "jaco"
urdf = "{kinova / "robots/kinova.urdf"}"
srdf = "{kinova / "srdf/kinova.srdf"}"
package_dirs = ["{robots_dir().parent.parent}"]
"""
    )
    cfg = load_toml(tmp_path / "service.toml")
    assert cfg.limits.measured_tolerance == 0.001
    arm, jaco = cfg.model_files
    assert arm.id == "my_arm" and arm.urdf == str(tmp_path / "robots/my_arm.urdf.xacro")
    reg = registration_of(arm, cfg.limits)
    assert reg.tip == "tool" and reg.lock == ("joint3",)
    reg = registration_of(jaco, cfg.limits)
    assert reg.tip == "j2s6s200_end_effector"  # the SRDF's chain
    robot = model_from_urdf("jaco", reg.urdf, reg.tip, reg.lock)
    assert robot.n == 6


@pytest.mark.parametrize(
    ("table", "match"),
    [
        ('urdf = "a.urdf"\ncolour = "red"', "unknown keys"),
        ('tip = "tool"', "needs urdf"),
        ('urdf = "a.urdf"', "needs tip"),
        ('urdf = "a.urdf"\ntip = "tool"\nlock = "j1"\nunlock = 3', "unlock must be a list"),
    ],
)
def test_bad_models_tables_are_refused(tmp_path: Path, table: str, match: str) -> None:
    (tmp_path / "s.toml").write_text(f"[[models]]\n{table}\n")
    with pytest.raises(InvalidOptions, match=match):
        load_toml(tmp_path / "s.toml")


def test_urdf_flags_and_their_errors(tmp_path: Path) -> None:
    path = write_arm(tmp_path)
    args = parser().parse_args(
        ["--urdf", str(path), "--tip", "tool", "--tip", "link2", "--unlock", "x",
         "--measured-tolerance", "0"]
    )  # fmt: skip
    cfg, _ = build(args)
    (model,) = cfg.model_files
    assert model.id == "my_arm" and model.tips == ("tool", "link2") and model.unlock == ("x",)
    assert cfg.limits.measured_tolerance == 0
    with pytest.raises(InvalidOptions, match="needs --tip"):
        build(parser().parse_args(["--urdf", str(path)]))
    with pytest.raises(InvalidOptions, match="need --urdf"):
        build(parser().parse_args(["--tip", "tool"]))
    with pytest.raises(InvalidOptions, match="measured_tolerance"):
        build(parser().parse_args(["--measured-tolerance", "1"]))


def test_registration_errors_name_the_file(tmp_path: Path) -> None:
    args = parser().parse_args(["--urdf", str(tmp_path / "nope.urdf"), "--tip", "tool"])
    (model,) = build(args)[0].model_files
    with pytest.raises(InvalidModel, match=r"nope\.urdf: no such file"):
        registration_of(model, Limits())
    big = parser().parse_args(["--urdf", str(write_arm(tmp_path)), "--tip", "tool"])
    (model,) = build(big)[0].model_files
    with pytest.raises(TooLarge, match="too large"):
        registration_of(model, Limits(max_urdf_bytes=200))
