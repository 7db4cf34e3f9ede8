"""The README's "Your own robot" snippets, run as written (file paths put in a test folder).

The TOML table is written beside the xacro arm it names and read by the service's own loader; the
two commands run as real processes in that folder: ``ik-service --urdf ...`` (with a free port and
a data directory of its own added) and ``ik register tiago.urdf ...`` (its ``--package-dir``
pointed at the installed example-robot-data).
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest
from conftest import PY, ROOT, free_port, poll
from tests.unit.test_own_robot_files import write_arm

from ik_service.models import model_from_urdf, robots_dir
from ik_service.wire.config import load_toml
from ik_service.wire.model_files import registration_of

pytestmark = pytest.mark.integration


def section() -> str:
    text = (ROOT / "README.md").read_text()
    return text.split("### Your own robot", 1)[1].split("\n### ", 1)[0]


def blocks(kind: str) -> list[str]:
    return re.findall(rf"```{kind}\n(.*?)```", section(), re.S)


def test_the_toml_table_registers_the_arm(tmp_path: Path) -> None:
    (toml,) = blocks("toml")
    write_arm(tmp_path)
    (tmp_path / "service.toml").write_text(toml)
    cfg = load_toml(tmp_path / "service.toml")
    (model,) = cfg.model_files
    assert model.id == "my_arm" and cfg.limits.measured_tolerance == 1e-4
    reg = registration_of(model, cfg.limits)
    robot = model_from_urdf(model.id, reg.urdf, reg.tip, reg.lock, unlock=reg.unlock)
    assert robot.joint_names == ["joint1", "joint2", "joint3"]
    assert str(tmp_path / "meshes" / "link.stl") in reg.urdf


def test_the_commands_start_and_register(tmp_path: Path) -> None:
    (sh,) = blocks("sh")
    start, register = [shlex.split(line) for line in sh.strip().splitlines()]
    assert start[0] == "ik-service" and register[:2] == ["ik", "register"]
    write_arm(tmp_path)
    shutil.copy(robots_dir() / "tiago_description/robots/tiago.urdf", tmp_path / register[2])
    register[register.index("--package-dir") + 1] = str(robots_dir().parent.parent)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "svc.log"
    with open(log, "wb") as err:
        svc = subprocess.Popen(
            [PY, "-m", "ik_service.wire.main", *start[1:], "--listen", endpoint,
             "--data-dir", str(tmp_path / "data"), "--models", "panda", "--workers", "1"],
            cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=err,
        )  # fmt: skip
        try:
            poll(
                lambda: svc.poll() is not None or '"msg": "ready"' in log.read_text(), 120, "ready"
            )
            assert svc.poll() is None, log.read_text()[-3000:]

            def ik(*args: str) -> subprocess.CompletedProcess[str]:
                return subprocess.run(
                    [PY, "-m", "ik_client.cli", "--connect", endpoint, *args],
                    cwd=tmp_path, capture_output=True, text=True, timeout=120,
                )  # fmt: skip

            done = ik(*register[1:])
            assert done.returncode == 0, done.stderr
            assert "registered tiago: 8 joints" in done.stdout
            described = ik("describe", "my_arm", "--json")
            assert described.returncode == 0, described.stderr
            assert '"joint3"' in described.stdout
        finally:
            svc.terminate()
            assert svc.wait(timeout=60) == 0, log.read_text()[-3000:]
