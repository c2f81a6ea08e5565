"""``exo compose secrets``: the compose bring-up's identities, TLS certificates and configs.

    exo compose secrets [--out deploy/compose/secrets] [--host NAME|IP ...] [--force]

``exo up`` makes a fresh credential per process for every run (exolink/access.py). A
compose deployment lives longer, so its secrets are made once, here, and rotated by
running the command again with ``--force``. In ``--out`` (mode 0700, every file 0600):

* ``zenoh-credentials.txt``: every identity's ``user:password``. It is the router's
  usrpwd dictionary, and the operator's tools read it as they read an ``exo up`` run
  directory (``exo torque enable --connect tls/127.0.0.1:7447 --run-dir DIR``);
* ``config-<service>.yaml``: one service container's config, ``deploy/compose/service-base.yaml``
  plus its identity and password, the router's TLS endpoint, the CA to trust and the
  CAN bus URL with the bus secret. Each container mounts its own file only;
* ``can.env``: ``EXO_CAN_SECRET`` for the CAN bus server (compose ``env_file``);
* ``tls/ca.pem`` (and its key, which no container mounts), ``tls/router.pem`` and
  ``tls/router-key.pem``: a private CA and the router's certificate, for ``localhost``,
  ``127.0.0.1`` and every ``--host`` (the names and addresses other hosts reach the
  router by, in a multi-host deployment);
* ``router.json5``: the router's config, with TLS on its listener, the usrpwd dictionary
  and the access rules of :func:`exolink.access.router_acl`.

The paths inside the configs are where the containers see the files (``--mount``,
``/secrets`` in deploy/docker-compose.yml). Certificates and keys come from the
``cryptography`` package; nothing of ours does cryptography.
"""

from __future__ import annotations

import copy
import datetime
import ipaddress
import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import typer
import yaml
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from rich.console import Console

from deploy.can_relay.server import SECRET_ENV as CAN_SECRET_ENV
from exolink import keys
from exolink.access import (
    CA_CERTIFICATE_FILE,
    CREDENTIALS_FILE,
    IDENTITIES,
    SERVICE_TOPICS,
    router_acl,
)
from exolink.config import load_config
from exolink.errors import ConfigError

COMPOSE_DIR = Path(__file__).resolve().parent
BASE_CONFIG = COMPOSE_DIR / "service-base.yaml"
DEFAULT_OUT = COMPOSE_DIR / "secrets"
DEFAULT_MOUNT = "/secrets"
DEFAULT_ROUTER_ENDPOINT = "tls/127.0.0.1:7447"
DEFAULT_CAN_PORT = 54701
CERT_DAYS = 825  # what browsers accept for a server certificate; rotate with --force
ROUTER_CONFIG = "router.json5"
CAN_ENV = "can.env"
CA_CERT = CA_CERTIFICATE_FILE
CA_KEY = "tls/ca-key.pem"
ROUTER_CERT = "tls/router.pem"
ROUTER_KEY = "tls/router-key.pem"


@dataclass(frozen=True)
class ComposeSecrets:
    out: Path
    files: list[Path]


def service_config_name(service: str) -> str:
    return f"config-{service}.yaml"


def write_private(path: Path, data: bytes | str) -> Path:
    """``data`` into ``path``, readable by its user only (in a directory that is too)."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "wb") as out:
        out.write(data.encode() if isinstance(data, str) else data)
    os.chmod(path, 0o600)
    return path


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _alt_names(hosts: list[str]) -> list[x509.GeneralName]:
    names: list[x509.GeneralName] = []
    for host in ["localhost", "127.0.0.1", *hosts]:
        try:
            entry: x509.GeneralName = x509.IPAddress(ipaddress.ip_address(host))
        except ValueError:
            if not host or any(c.isspace() for c in host) or "/" in host:
                raise ConfigError(
                    f"--host {host!r} is neither a host name nor an IP address"
                ) from None
            entry = x509.DNSName(host)
        if entry not in names:
            names.append(entry)
    return names


def make_certificates(hosts: list[str]) -> dict[str, bytes]:
    """A private CA and a router certificate it signs (ECDSA P-256), as PEM."""
    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "exo compose CA")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=CERT_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(ca_key, hashes.SHA256())
    )
    router_key = ec.generate_private_key(ec.SECP256R1())
    router = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "zenoh-router")]))
        .issuer_name(ca_name)
        .public_key(router_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=CERT_DAYS))
        .add_extension(x509.SubjectAlternativeName(_alt_names(hosts)), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    return {
        CA_CERT: ca.public_bytes(serialization.Encoding.PEM),
        CA_KEY: _pem_key(ca_key),
        ROUTER_CERT: router.public_bytes(serialization.Encoding.PEM),
        ROUTER_KEY: _pem_key(router_key),
    }


def router_config(
    endpoint: str, mount: str, device: str = keys.DEFAULT_DEVICE
) -> dict[str, object]:
    """The router's config (JSON, which is JSON5): TLS listener, usrpwd, and the access
    rules of ``device``'s stack."""
    return {
        "mode": "router",
        "listen": {"endpoints": [endpoint]},
        "connect": {"endpoints": []},
        # Never multicast; the clients name the router, and the router no one else.
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "auth": {"usrpwd": {"dictionary_file": f"{mount}/{CREDENTIALS_FILE}"}},
            "link": {
                "tls": {
                    "listen_certificate": f"{mount}/{ROUTER_CERT}",
                    "listen_private_key": f"{mount}/{ROUTER_KEY}",
                }
            },
        },
        "access_control": router_acl(device),
    }


def _check_endpoint(endpoint: str) -> None:
    if not endpoint.startswith("tls/") or ":" not in endpoint[4:]:
        raise ConfigError(
            f"router endpoint {endpoint!r} must be tls/HOST:PORT, e.g. {DEFAULT_ROUTER_ENDPOINT}"
        )


def write_compose_secrets(
    out: Path = DEFAULT_OUT,
    *,
    hosts: list[str] | None = None,
    mount: str = DEFAULT_MOUNT,
    router_endpoint: str = DEFAULT_ROUTER_ENDPOINT,
    can_port: int = DEFAULT_CAN_PORT,
    force: bool = False,
    base_config: Path = BASE_CONFIG,
) -> ComposeSecrets:
    """Write every file the module docstring lists into ``out``."""
    _check_endpoint(router_endpoint)
    if not mount.startswith("/"):
        raise ConfigError(f"--mount {mount!r} must be an absolute path inside the containers")
    if not 0 < can_port < 65536:
        raise ConfigError(f"CAN bus port {can_port} is not a TCP port")
    if (out / CREDENTIALS_FILE).exists() and not force:
        raise ConfigError(
            f"{out} already holds compose secrets; --force replaces every one "
            "of them (each container then needs its new config)"
        )
    out.mkdir(mode=0o700, parents=True, exist_ok=True)
    out.chmod(0o700)
    files: list[Path] = []
    certificates = make_certificates(list(hosts or []))
    for name, pem in certificates.items():
        files.append(write_private(out / name, pem))
    passwords = {name: secrets.token_urlsafe(18) for name in IDENTITIES}
    files.append(
        write_private(out / CREDENTIALS_FILE, "".join(f"{n}:{p}\n" for n, p in passwords.items()))
    )
    try:
        base = yaml.safe_load(base_config.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"cannot read the compose base config {base_config}: {exc}") from exc
    device = load_config(base_config).run.device
    files.append(
        write_private(
            out / ROUTER_CONFIG,
            json.dumps(router_config(router_endpoint, mount, device), indent=1),
        )
    )
    can_secret = secrets.token_urlsafe(24)
    files.append(write_private(out / CAN_ENV, f"{CAN_SECRET_ENV}={can_secret}\n"))
    for service in SERVICE_TOPICS:
        tree = copy.deepcopy(base)
        tree["zenoh"] = {
            **(tree.get("zenoh") or {}),
            "mode": "client",
            "connect": [router_endpoint],
            "listen": [],
            "identity": service,
            "password": passwords[service],
            "tls_root_ca": f"{mount}/{CA_CERT}",
        }
        tree["can"] = {
            **(tree.get("can") or {}),
            "interface": "remote",
            "channel": f"ws://127.0.0.1:{can_port}/{can_secret}",
        }
        path = write_private(
            out / service_config_name(service), yaml.safe_dump(tree, sort_keys=False)
        )
        load_config(path)  # the services must be able to load what was written
        files.append(path)
    return ComposeSecrets(out, files)


compose_app = typer.Typer(no_args_is_help=True)


@compose_app.command("secrets")
def secrets_command(
    out: Annotated[
        Path, typer.Option("--out", help="Where to write them (made mode 0700).")
    ] = DEFAULT_OUT,
    host: Annotated[
        list[str] | None,
        typer.Option(
            "--host",
            help="Another name or IP address clients reach the router by (the "
            "multi-host profile); localhost and 127.0.0.1 are always in its certificate. "
            "Repeatable.",
        ),
    ] = None,
    router_endpoint: Annotated[
        str,
        typer.Option(
            "--router-endpoint", help="The router's TLS listener, as every client names it."
        ),
    ] = DEFAULT_ROUTER_ENDPOINT,
    mount: Annotated[
        str, typer.Option("--mount", help="Where the containers see these files.")
    ] = DEFAULT_MOUNT,
    can_port: Annotated[
        int, typer.Option("--can-port", help="The CAN bus server's port on 127.0.0.1.")
    ] = DEFAULT_CAN_PORT,
    force: Annotated[
        bool, typer.Option("--force", help="Replace existing secrets (rotates every credential).")
    ] = False,
) -> None:
    """Identities, TLS certificates and per-service configs for docker-compose."""
    made = write_compose_secrets(
        out,
        hosts=list(host or []),
        mount=mount,
        router_endpoint=router_endpoint,
        can_port=can_port,
        force=force,
    )
    console = Console(soft_wrap=True)
    console.print(
        f"wrote {len(made.files)} files to {made.out} (mode 0600; the CA's key "
        f"{made.out / CA_KEY} stays on this machine: no container mounts it)"
    )
    console.print(
        "start: EXO_UID=$(id -u) EXO_GID=$(id -g) docker compose -f deploy/docker-compose.yml up"
    )
    console.print(f"operator: exo torque enable --connect {router_endpoint} --run-dir {made.out}")
