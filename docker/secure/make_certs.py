"""Make the secure profile: a CA, certificates, and the zenoh configs that use them.

::

    python docker/secure/make_certs.py --out secure/
    python docker/secure/make_certs.py --out secure/ --client alice=operator   # one more client

Writes into ``--out`` (created with mode 0700):

- ``ca.crt`` / ``ca.key``: the certificate authority (EC P-256, self-signed). Every zenoh process
  of the deployment trusts ``ca.crt``; ``ca.key`` is needed only to issue more certificates: keep
  it off the machines that run the service (move it away once everything is issued).
- ``router.crt`` / ``router.key``: the router's server certificate (CN ``ik-router``; its
  subjectAltNames are ``localhost``, ``127.0.0.1``, ``::1`` and every ``--san``), checked by the
  connecting side (``verify_name_on_connect``).
- ``service.crt`` / ``service.key`` (CN ``ik-service``) and one client certificate per role:
  ``observer``, ``operator``, ``admin`` (CN ``ik-observer``, ``ik-operator``, ``ik-admin``), plus
  one for each ``--client NAME=ROLE`` (the role's CN, the name in the O field and the file names).
  The router's ACL grants rights by the certificate's common name, so every certificate of a role
  has the role's CN.
- ``router.json5``, ``service.json5``, ``observer.json5``, ``operator.json5``, ``admin.json5`` (and
  ``NAME.json5`` per extra client): the zenoh configs next to this script with the certificate
  paths pointing at ``--cert-dir`` (default: ``--out`` itself) and the router's endpoints set by
  ``--listen`` / ``--connect``; written into ``--config-out`` (default: ``--out``). Render a
  second set for another place with the same certificates, e.g. configs for the host beside those
  for containers (``--config-out host/ --connect tls/127.0.0.1:7447``).

Private keys are PKCS#8 PEM without a passphrase (zenoh reads them so), created with mode 0600
and never overwritten; an existing CA in ``--out`` is reused, so running the script again with a
new ``--client`` issues only what is missing. ``--renew`` re-issues the leaf certificates (same CA).

Needs the ``cryptography`` package (in the ``dev`` extra; or ``pip install cryptography``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

HERE = Path(__file__).resolve().parent
ROLES = ("observer", "operator", "admin")
"""Client roles; each has a config template ``<role>.json5`` next to this script."""
COMMON_NAMES = {
    "router": "ik-router",
    "service": "ik-service",
    "observer": "ik-observer",
    "operator": "ik-operator",
    "admin": "ik-admin",
}
"""Certificate common name of each identity: what the router's ACL subjects match."""
TEMPLATE_CERT_DIR = "/etc/ik-secure"
"""Certificate folder the templates name (where the Docker instructions mount the certificates)."""
TEMPLATE_ENDPOINT = "tls/127.0.0.1:7447"
"""The router endpoint the templates name (router: listen; everyone else: connect)."""
DEFAULT_SANS = ("localhost", "127.0.0.1", "::1")
NAME_RE = re.compile(r"^[a-z][a-z0-9_-]{0,31}$")


@dataclass(frozen=True)
class Identity:
    """One certificate to issue.

    Attributes:
        name: file stem (``operator`` -> ``operator.crt``, ``operator.key``, ``operator.json5``).
        role: ``router``, ``service`` or a client role.
        common_name: the certificate's CN.
    """

    name: str
    role: str
    common_name: str


def _write_private(path: Path, data: bytes) -> None:
    """Create ``path`` with mode 0600 (never overwrite a key)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _write_public(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.chmod(0o644)
    tmp.replace(path)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def _load_or_make_key(path: Path) -> ec.EllipticCurvePrivateKey:
    if path.exists():
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            raise SystemExit(f"{path}: not an EC private key")
        return key
    key = ec.generate_private_key(ec.SECP256R1())
    _write_private(path, _key_pem(key))
    return key


def _name(common_name: str, organization: str = "ik-service") -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, organization),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def make_ca(out: Path, days: int) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """Load the CA in ``out`` or create it (``ca.key`` 0600, ``ca.crt``)."""
    key_path, crt_path = out / "ca.key", out / "ca.crt"
    if crt_path.exists() and key_path.exists():
        return x509.load_pem_x509_certificate(crt_path.read_bytes()), _load_or_make_key(key_path)
    if crt_path.exists() != key_path.exists():
        raise SystemExit(f"{out}: found only one of ca.crt and ca.key; remove it or restore both")
    key = _load_or_make_key(key_path)
    now = dt.datetime.now(dt.UTC)
    name = _name("ik-service CA")
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    _write_public(crt_path, cert.public_bytes(serialization.Encoding.PEM))
    return cert, key


def _san(names: Sequence[str]) -> x509.SubjectAlternativeName:
    entries: list[x509.GeneralName] = []
    for n in dict.fromkeys(names):
        try:
            entries.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            entries.append(x509.DNSName(n))
    return x509.SubjectAlternativeName(entries)


def issue(
    out: Path,
    ident: Identity,
    ca: tuple[x509.Certificate, ec.EllipticCurvePrivateKey],
    days: int,
    sans: Sequence[str] = (),
    renew: bool = False,
) -> bool:
    """Issue ``<name>.crt`` (and ``<name>.key`` if missing); False when kept (exists, no renew)."""
    crt_path, key_path = out / f"{ident.name}.crt", out / f"{ident.name}.key"
    if crt_path.exists() and key_path.exists() and not renew:
        return False
    ca_cert, ca_key = ca
    key = _load_or_make_key(key_path)
    now = dt.datetime.now(dt.UTC)
    server = ident.role == "router"
    usages = [ExtendedKeyUsageOID.SERVER_AUTH] if server else [ExtendedKeyUsageOID.CLIENT_AUTH]
    org = "ik-service" if ident.name == ident.role else f"ik-service {ident.name}"
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(ident.common_name, org))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
        .add_extension(_san([*sans] if server else [ident.common_name]), critical=False)
    )
    cert = builder.sign(ca_key, hashes.SHA256())
    _write_public(crt_path, cert.public_bytes(serialization.Encoding.PEM))
    return True


def render_config(
    template: str, ident: Identity, cert_dir: str, listen: Sequence[str], connect: str
) -> str:
    """A config template with the certificate folder, file names and router endpoints filled in.

    Raises:
        ValueError: the template lacks the placeholders this function replaces.
    """
    if TEMPLATE_CERT_DIR not in template or f'"{TEMPLATE_ENDPOINT}"' not in template:
        raise ValueError(f"template for {ident.role} lacks {TEMPLATE_CERT_DIR} or the endpoint")
    text = template.replace(f"{TEMPLATE_CERT_DIR}/", cert_dir.rstrip("/") + "/")
    if ident.name != ident.role:
        text = text.replace(f"/{ident.role}.crt", f"/{ident.name}.crt")
        text = text.replace(f"/{ident.role}.key", f"/{ident.name}.key")
    endpoints = ", ".join(f'"{e}"' for e in (listen if ident.role == "router" else [connect]))
    return text.replace(f'"{TEMPLATE_ENDPOINT}"', endpoints)


def parser() -> argparse.ArgumentParser:
    """The command line."""
    p = argparse.ArgumentParser(
        prog="make_certs.py", description=__doc__.splitlines()[0] if __doc__ else None
    )
    p.add_argument("--out", required=True, type=Path, help="output folder (created, mode 0700)")
    p.add_argument(
        "--cert-dir",
        help="folder the configs name for the certificates (default: --out, absolute); e.g. "
        f"{TEMPLATE_CERT_DIR} when they are mounted there in a container",
    )
    p.add_argument(
        "--config-out",
        type=Path,
        help="folder for the rendered configs (default: --out)",
    )
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"router listen endpoint, repeatable (default {TEMPLATE_ENDPOINT})",
    )
    p.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="router endpoint the service and clients connect to (default: the first --listen)",
    )
    p.add_argument(
        "--san",
        action="append",
        default=[],
        metavar="NAME",
        help="another DNS name or IP address of the router (its certificate's subjectAltName)",
    )
    p.add_argument(
        "--client",
        action="append",
        default=[],
        metavar="NAME=ROLE",
        help=f"one more client certificate and config; ROLE in {ROLES}",
    )
    p.add_argument("--days", type=int, default=365, help="validity of the certificates [days]")
    p.add_argument("--ca-days", type=int, default=3650, help="validity of a new CA [days]")
    p.add_argument("--renew", action="store_true", help="re-issue existing leaf certificates")
    return p


def identities(extra: Sequence[str]) -> list[Identity]:
    """Router, service, one identity per role, then the ``NAME=ROLE`` extras."""
    out = [Identity(n, n, COMMON_NAMES[n]) for n in ("router", "service", *ROLES)]
    for spec in extra:
        name, sep, role = spec.partition("=")
        if not sep or role not in ROLES or not NAME_RE.match(name):
            raise SystemExit(
                f"--client {spec!r}: expected NAME=ROLE with NAME matching {NAME_RE.pattern} "
                f"and ROLE one of {ROLES}"
            )
        if name in COMMON_NAMES or name == "ca":
            raise SystemExit(f"--client {spec!r}: the name {name!r} is taken")
        out.append(Identity(name, role, COMMON_NAMES[role]))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Issue what is missing and (re)write the configs."""
    args = parser().parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    out.chmod(0o700)
    listen = args.listen or [TEMPLATE_ENDPOINT]
    connect = args.connect or listen[0]
    if re.search(r"/(0\.0\.0\.0|\[::\]):", connect):
        raise SystemExit(f"--connect {connect}: give the router's name or address, not {connect}")
    cert_dir = args.cert_dir or str(out.resolve())
    idents = identities(args.client)
    ca = make_ca(out, args.ca_days)
    sans = [*DEFAULT_SANS, *args.san]
    for ident in idents:
        made = issue(out, ident, ca, args.days, sans, renew=args.renew)
        print(f"{'issued ' if made else 'kept   '} {ident.name}.crt (CN {ident.common_name})")
    config_out: Path = args.config_out or out
    config_out.mkdir(parents=True, exist_ok=True)
    for ident in idents:
        template = (HERE / f"{ident.role}.json5").read_text()
        text = render_config(template, ident, cert_dir, listen, connect)
        _write_public(config_out / f"{ident.name}.json5", text.encode())
    print(f"configs: {', '.join(f'{i.name}.json5' for i in idents)} in {config_out}")
    print(f"keep {out / 'ca.key'} safe: whoever holds it can issue any role")
    return 0


if __name__ == "__main__":
    sys.exit(main())
