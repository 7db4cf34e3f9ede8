"""The Docker files run commands that exist and parse (no Docker engine runs here)."""

from __future__ import annotations

from pathlib import Path

import yaml

from ik_client import router
from ik_service.wire import main as service_main
from ik_service.wire.config import load_toml

ROOT = Path(__file__).resolve().parents[2]


def test_compose_commands_parse() -> None:
    compose = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
    svc = compose["services"]
    args = service_main.parser().parse_args(
        ["--service-config", "docker/service.toml", *svc["ik-service"]["command"]]
    )
    cfg, _zconf = service_main.build(args)
    assert cfg.workers == 2 and args.mode == "client" and args.connect == ["tcp/router:7447"]
    assert svc["router"]["entrypoint"][-1] == "ik_client.router"
    assert (
        ROOT / svc["sample-client"]["entrypoint"][1].replace("/app/examples", "clients/examples")
    ).is_file()
    assert callable(router.main)


def test_dockerfile_runs_as_non_root_with_the_sample_config() -> None:
    text = (ROOT / "docker" / "Dockerfile").read_text()
    assert text.count("FROM ") >= 2 and "USER ik" in text
    assert "docker/service.toml" in text
    load_toml(ROOT / "docker" / "service.toml")


def test_dockerfile_warm_up_command_runs() -> None:
    """The build-time warm-up (numba kernels into the cache) is a command that works."""
    import re
    import subprocess
    import sys

    text = (ROOT / "docker" / "Dockerfile").read_text().replace("\\\n", "")
    match = re.search(r'RUN python -c "([^"]+)"', text)
    assert match is not None
    subprocess.run([sys.executable, "-c", match.group(1)], check=True, timeout=300)
