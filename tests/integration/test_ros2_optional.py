"""Without ``--ros2`` the adapter costs nothing: none of its modules (nor rosbags) is imported,
and a session asking for ROS 2 streams is refused with a message naming the flag."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from tests.integration.conftest import ROOT, free_port

pytestmark = pytest.mark.integration

SCRIPT = """
import json, sys
from ik_service.wire import main as m
from ik_service.wire.service import IKService
args = m.parser().parse_args(["--models", "panda", "--workers", "1", "--no-data-dir",
                              "--listen", sys.argv[1]])
cfg, zconf = m.build(args)
assert m.ros2_config(args, cfg) is None
service = IKService(cfg, zconf)
service.start()
try:
    joints = {"name": service.registry.get("panda").joint_names, "position": [0.0] * 7}
    joints["position"][3] = -1.5
    reply = service.sessions.handle(
        "open", "panda", {"v": 1, "initial": joints, "ros2": {"controller": "c"}}
    )
    loaded = sorted(n for n in sys.modules if n.startswith(("ik_service.ros2", "rosbags", "mcap")))
finally:
    service.close()
print(json.dumps({"loaded": loaded, "code": reply["error_code"], "message": reply["message"]}))
"""


def test_service_without_ros2_imports_none_of_it() -> None:
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, f"tcp/127.0.0.1:{free_port()}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
        check=True,
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["loaded"] == []
    assert result["code"] == -1007  # INVALID_OPTIONS
    assert "--ros2" in result["message"]
