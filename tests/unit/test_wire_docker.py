"""The Docker files run commands that exist and parse (no Docker engine runs here)."""

from __future__ import annotations

import json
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


def test_the_image_keeps_registered_models_in_a_volume() -> None:
    text = (ROOT / "docker" / "Dockerfile").read_text()
    data_dir = load_toml(ROOT / "docker" / "service.toml").data_dir
    assert data_dir is not None and f"VOLUME {data_dir}" in text
    assert f"chown ik:ik {data_dir}" in text


def test_dockerfile_warm_up_command_runs() -> None:
    """The build-time warm-up (numba kernels into the cache) is a command that works."""
    import re
    import subprocess
    import sys

    text = (ROOT / "docker" / "Dockerfile").read_text().replace("\\\n", "")
    match = re.search(r'RUN python -c "([^"]+)"', text)
    assert match is not None
    subprocess.run([sys.executable, "-c", match.group(1)], check=True, timeout=300)


def _documented_commands(text: str, prefix: str) -> list[list[str]]:
    """Shell commands in a file's ``#`` comments that start with ``prefix`` (``\\`` continued)."""
    import shlex

    lines = [line.lstrip("#").strip() for line in text.splitlines() if line.startswith("#")]
    out, i = [], 0
    while i < len(lines):
        if lines[i].startswith(prefix):
            cmd = lines[i]
            while cmd.endswith("\\"):
                i += 1
                cmd = cmd[:-1] + " " + lines[i]
            out.append(shlex.split(cmd))
        i += 1
    return out


def test_secure_compose_runs_the_profile_that_make_certs_documents(tmp_path: Path) -> None:
    import subprocess
    import sys

    import zenoh

    from ik_client import cli

    text = (ROOT / "docker" / "compose.secure.yaml").read_text()
    compose = yaml.safe_load(text)
    svc = compose["services"]
    # the documented commands, run against a temporary folder instead of docker/secure/certs
    commands = _documented_commands(text, "python docker/secure/make_certs.py")
    assert len(commands) == 2
    certs, host = tmp_path / "certs", tmp_path / "host"
    for cmd in commands:
        args = [a.replace("docker/secure/certs", str(certs)) for a in cmd[2:]]
        args = [a.replace("secure/host", str(host)) for a in args]
        subprocess.run([sys.executable, str(ROOT / cmd[1]), *args], check=True, timeout=60)
    # every container mounts the certificates where the configs say they are
    for name in ("router", "ik-service", "sample-client"):
        assert svc[name]["volumes"] == ["./secure/certs:/etc/ik-secure:ro"], name
    mounted = {"/etc/ik-secure": certs}

    def local(path: str) -> Path:
        head, _, tail = path.rpartition("/")
        return mounted[head] / tail

    assert svc["router"]["entrypoint"][-1] == "ik_client.router"
    router_conf = zenoh.Config.from_file(str(local(svc["router"]["command"][1])))
    assert json.loads(router_conf.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    assert json.loads(router_conf.get_json("access_control/default_permission")) == "deny"
    command = list(svc["ik-service"]["command"])
    command[1] = str(local(command[1]))
    args = service_main.parser().parse_args(["--service-config", "docker/service.toml", *command])
    cfg, zconf = service_main.build(args)
    assert cfg.workers == 2
    assert json.loads(zconf.get_json("listen/endpoints")) == []  # the service listens nowhere
    assert json.loads(zconf.get_json("connect/endpoints")) == ["tls/router:7447"]
    assert json.loads(zconf.get_json("transport/link/tls/connect_certificate")) == (
        "/etc/ik-secure/service.crt"
    )
    assert (certs / "service.crt").is_file()
    client = svc["sample-client"]
    assert client["entrypoint"] == ["ik"]
    parsed = cli.parser().parse_args(client["command"])
    assert parsed.command == "solve" and local(parsed.config).is_file()
    # the host's configs point at the same certificates, through the published port
    operator = zenoh.Config.from_file(str(host / "operator.json5"))
    assert json.loads(operator.get_json("connect/endpoints")) == ["tls/127.0.0.1:7447"]
    assert json.loads(operator.get_json("transport/link/tls/connect_private_key")) == str(
        (certs / "operator.key").resolve()
    )
    assert svc["router"]["ports"] == ["127.0.0.1:7447:7447"]


def test_dockerfile_says_it_listens_on_all_interfaces_and_how_to_secure_it() -> None:
    text = (ROOT / "docker" / "Dockerfile").read_text()
    assert "ALL INTERFACES" in text and "tcp/0.0.0.0:7447" in text
    assert "/etc/ik-secure/service.json5" in text and "docker/compose.secure.yaml" in text
    assert (ROOT / "docker" / "compose.secure.yaml").is_file()
    assert (ROOT / "docker" / "secure" / "service.json5").is_file()
    assert (ROOT / "SECURITY.md").is_file()
