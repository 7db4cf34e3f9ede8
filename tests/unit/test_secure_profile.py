"""docker/secure/make_certs.py and the configs it renders (real certificates, real zenoh configs).

The end-to-end behaviour of the profile (who may connect, what each role may do) is in
tests/integration/test_secure.py; here: the files themselves, and the client's connect errors.
"""

from __future__ import annotations

import json
import socket
import stat
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import zenoh
from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from ik_client import ConnectError, IKClient

ROOT = Path(__file__).resolve().parents[2]
SECURE = ROOT / "docker" / "secure"
MAKE_CERTS = SECURE / "make_certs.py"
NAMES = ("router", "service", "observer", "operator", "admin")


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(MAKE_CERTS), *args], capture_output=True, text=True, timeout=60
    )


def cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def cn(c: x509.Certificate) -> str:
    return str(c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)


def get(conf: zenoh.Config, key: str) -> Any:
    return json.loads(conf.get_json(key))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def profile(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("profile") / "certs"
    done = run("--out", str(out), "--client", "alice=operator", "--san", "router")
    assert done.returncode == 0, done.stderr
    return out


def test_certificates_chain_to_the_ca_with_one_common_name_per_role(profile: Path) -> None:
    ca = cert(profile / "ca.crt")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    expected = {
        "router": "ik-router",
        "service": "ik-service",
        "observer": "ik-observer",
        "operator": "ik-operator",
        "admin": "ik-admin",
        "alice": "ik-operator",
    }
    for name, common_name in expected.items():
        c = cert(profile / f"{name}.crt")
        c.verify_directly_issued_by(ca)
        assert cn(c) == common_name
        usage = c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        want = (
            ExtendedKeyUsageOID.SERVER_AUTH if name == "router" else ExtendedKeyUsageOID.CLIENT_AUTH
        )
        assert list(usage) == [want]
        assert not c.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    sans = cert(profile / "router.crt").extensions.get_extension_for_class(
        x509.SubjectAlternativeName
    )
    assert set(sans.value.get_values_for_type(x509.DNSName)) == {"localhost", "router"}
    assert {str(a) for a in sans.value.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "::1"}
    # a certificate from another run of the script (another CA) does not chain to this CA
    other = profile.parent / "other"
    assert run("--out", str(other)).returncode == 0
    with pytest.raises((ValueError, InvalidSignature)):
        cert(other / "operator.crt").verify_directly_issued_by(ca)


def test_private_keys_are_owner_only_and_never_overwritten(profile: Path) -> None:
    assert stat.S_IMODE(profile.stat().st_mode) == 0o700
    keys = sorted(profile.glob("*.key"))
    assert {k.stem for k in keys} == {"ca", *NAMES, "alice"}
    for k in keys:
        assert stat.S_IMODE(k.stat().st_mode) == 0o600, k
    before = {k.name: k.read_bytes() for k in keys}
    crt_before = (profile / "operator.crt").read_bytes()
    again = run("--out", str(profile), "--client", "alice=operator", "--san", "router")
    assert again.returncode == 0 and "kept" in again.stdout
    assert {k.name: k.read_bytes() for k in profile.glob("*.key")} == before
    assert (profile / "operator.crt").read_bytes() == crt_before
    renewed = run("--out", str(profile), "--renew", "--client", "alice=operator", "--san", "router")
    assert renewed.returncode == 0, renewed.stderr
    assert (profile / "operator.crt").read_bytes() != crt_before  # new certificate ...
    assert {k.name: k.read_bytes() for k in profile.glob("*.key")} == before  # ... same key
    key = serialization.load_pem_private_key((profile / "operator.key").read_bytes(), None)
    assert cert(profile / "operator.crt").public_key() == key.public_key()


def test_rendered_configs_name_this_folder_and_endpoint(profile: Path, tmp_path: Path) -> None:
    port = free_port()
    host = tmp_path / "host"
    done = run("--out", str(profile), "--config-out", str(host), "--listen",
               f"tls/127.0.0.1:{port}", "--client", "alice=operator")  # fmt: skip
    assert done.returncode == 0, done.stderr
    router = zenoh.Config.from_file(str(host / "router.json5"))
    assert get(router, "mode") == "router"
    assert get(router, "listen/endpoints") == [f"tls/127.0.0.1:{port}"]
    assert get(router, "transport/link/protocols") == ["tls"]
    assert get(router, "transport/link/tls/enable_mtls") is True
    assert get(router, "access_control/enabled") is True
    assert get(router, "access_control/default_permission") == "deny"
    assert get(router, "scouting/gossip/enabled") is False
    assert get(router, "transport/link/tls/listen_private_key") == str(profile / "router.key")
    for name in ("service", "observer", "operator", "admin", "alice"):
        conf = zenoh.Config.from_file(str(host / f"{name}.json5"))
        assert get(conf, "mode") == "client"
        assert get(conf, "listen/endpoints") == []  # nothing can connect around the router
        assert get(conf, "connect/endpoints") == [f"tls/127.0.0.1:{port}"]
        tls = get(conf, "transport/link/tls")
        assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
        assert tls["root_ca_certificate"] == str(profile / "ca.crt")
        assert tls["connect_certificate"] == str(profile / f"{name}.crt")
        assert tls["connect_private_key"] == str(profile / f"{name}.key")
    # The router's ACL is valid for zenoh: a router opens with it.
    with zenoh.open(router):
        pass


def test_container_paths_and_a_connect_endpoint_other_than_listen(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    done = run("--out", str(out), "--cert-dir", "/etc/ik-secure", "--listen", "tls/0.0.0.0:7447",
               "--connect", "tls/router:7447", "--san", "router")  # fmt: skip
    assert done.returncode == 0, done.stderr
    router = zenoh.Config.from_file(str(out / "router.json5"))
    assert get(router, "listen/endpoints") == ["tls/0.0.0.0:7447"]
    assert get(router, "transport/link/tls/root_ca_certificate") == "/etc/ik-secure/ca.crt"
    svc = zenoh.Config.from_file(str(out / "service.json5"))
    assert get(svc, "connect/endpoints") == ["tls/router:7447"]
    bad = run("--out", str(tmp_path / "x"), "--listen", "tls/0.0.0.0:7447")
    assert bad.returncode != 0 and "--connect" in bad.stderr
    bad = run("--out", str(tmp_path / "x"), "--client", "router=admin")
    assert bad.returncode != 0 and "taken" in bad.stderr
    bad = run("--out", str(tmp_path / "x"), "--client", "bob=root")
    assert bad.returncode != 0 and "ROLE" in bad.stderr


def test_committed_templates_are_valid_zenoh_configs() -> None:
    for name in NAMES:
        text = (SECURE / f"{name}.json5").read_text()
        assert "zenoh 1.10" in text  # the version they were written for
        conf = zenoh.Config.from_file(str(SECURE / f"{name}.json5"))
        assert get(conf, "scouting/multicast/enabled") is False
        paths = [v for k, v in get(conf, "transport/link/tls").items() if isinstance(v, str)]
        assert paths and all(p.startswith("/etc/ik-secure/") for p in paths), paths


def test_keys_and_generated_profiles_are_ignored_by_git() -> None:
    for path in ("docker/secure/certs/ca.key", "secure/operator.key", "any/where/x.key"):
        done = subprocess.run(
            ["git", "check-ignore", "-q", path], cwd=ROOT, capture_output=True, timeout=30
        )
        assert done.returncode == 0, f"{path} is not ignored"
    tracked = subprocess.run(
        ["git", "ls-files", "docker/secure"], cwd=ROOT, capture_output=True, text=True, timeout=30
    )
    assert ".key" not in tracked.stdout and ".crt" not in tracked.stdout


def test_connect_errors_name_the_cause(tmp_path: Path, profile: Path) -> None:
    port = free_port()
    with pytest.raises(ConnectError, match="nothing accepts connections"):
        IKClient(f"tcp/127.0.0.1:{port}", mode="client").open()
    conf = tmp_path / "operator.json5"
    text = (profile / "operator.json5").read_text()
    conf.write_text(text.replace(str(profile / "operator.key"), str(tmp_path / "missing.key")))
    with pytest.raises(ConnectError, match="cannot read transport/link/tls/connect_private_key"):
        IKClient(config=str(conf)).open()
    with pytest.raises(ValueError, match="zenoh config file"):
        IKClient(config=str(tmp_path / "absent.json5")).open()
