"""Certificates, passwords and zenoh files of a secure link on a LAN (``docs/deploy.md``).

One project certificate authority (CA) signs three certificates: the body's (a TLS server
certificate whose subject alternative names are the addresses the body is reached at) and the
brain's and the dashboard's (TLS client certificates).  Each certificate's common name is its
role (``body``, ``brain``, ``dashboard``); the access-control list of the body names its peers by
that common name *and* by their user name, so a stolen password without the certificate, or the
reverse, is not enough.

:func:`write_secure_set` writes a ready-to-use folder::

    ca.pem                 the CA certificate (every process needs it)
    ca-key.pem             the CA key (only to sign more certificates: keep it off the robot)
    body.pem, body-key.pem             the body's certificate and key
    brain.pem, brain-key.pem           the brain's
    dashboard.pem, dashboard-key.pem   the dashboard's
    passwords.txt          ``user:password`` of brain and dashboard, read by the body only
    body.json5             the body's zenoh file: configs/zenoh/lan-secure.json5 filled in
    brain.json5, dashboard.json5       the connecting sides' zenoh files

Keys, ``passwords.txt`` and the zenoh files (which hold a password each) are written with mode
0600.  Paths inside the zenoh files are absolute: those of ``--install-dir`` if given (where
the folder will be on the machine that runs it), else of ``--out``.

Command line: ``python -m robot_runtime.transport.certs --out DIR --address 192.168.1.10
--port 7447`` (``--help`` for the rest).
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import re
import secrets
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

try:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
except ImportError as exc:  # an optional dependency: say how to get it
    raise ImportError(
        "making certificates needs the cryptography package: "
        "pip install 'robot-runtime[secure]' (or pip install 'cryptography>=42')"
    ) from exc

from robot_runtime.errors import ConfigError
from robot_runtime.transport.keys import ROLES, check_prefix, default_prefix

#: The template of the body's zenoh file, relative to a ``configs`` folder.
TEMPLATE = Path("zenoh") / "lan-secure.json5"
#: Placeholders of the template, replaced by :func:`render_body_config`.
PLACEHOLDERS = ("<BODY_ADDRESS>", "<PORT>", "<CERT_DIR>", "<PREFIX>")
#: Default validity of the certificates (days): a little over two years.
DEFAULT_DAYS = 825
#: The roles that connect to the body, each with a user name (its role) and a password.
CONNECTING = ("brain", "dashboard")
#: The robot whose prefix the files are written for when none is given.
DEFAULT_ROBOT = "small14"

_PRIVATE = 0o600
_USER = re.compile(r"[A-Za-z0-9_\-.]+")


@dataclass(frozen=True, slots=True)
class SecureSet:
    """What :func:`write_secure_set` wrote (paths as written on this machine).

    Attributes:
        folder: the output folder.
        endpoint: the body's endpoint, e.g. ``tls/192.168.1.10:7447``.
        prefix: the robot's key prefix the access-control list is written for.
        ca: the CA certificate.
        configs: the zenoh file of each role (``body``, ``brain``, ``dashboard``).
        passwords_file: the body's ``user:password`` dictionary.
        passwords: the password of each connecting role (brain, dashboard).
    """

    folder: Path
    endpoint: str
    prefix: str
    ca: Path
    configs: Mapping[str, Path]
    passwords_file: Path
    passwords: Mapping[str, str]

    def cert(self, role: str) -> Path:
        """The certificate of ``role``."""
        return self.folder / f"{role}.pem"

    def key(self, role: str) -> Path:
        """The private key of ``role``."""
        return self.folder / f"{role}-key.pem"


# --------------------------------------------------------------------------- certificates


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _name(common_name: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "robot-runtime"),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def _validity(days: int) -> tuple[datetime.datetime, datetime.datetime]:
    if days < 1:
        raise ValueError(f"a certificate must be valid for at least 1 day, not {days}")
    now = datetime.datetime.now(datetime.UTC)
    # a little slack backwards: a robot whose clock is a few minutes behind still accepts it
    return now - datetime.timedelta(hours=1), now + datetime.timedelta(days=days)


def make_ca(
    common_name: str = "robot-runtime CA", days: int = DEFAULT_DAYS
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A new self-signed CA (ECDSA P-256) that may sign end certificates only.

    Returns:
        its private key and certificate.
    """
    key = _new_key()
    start, end = _validity(days)
    public = key.public_key()
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(_name(common_name))
        .public_key(public)
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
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
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(public), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _subject_alt_names(addresses: Sequence[str]) -> list[x509.GeneralName]:
    names: list[x509.GeneralName] = []
    for address in addresses:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(address.strip("[]"))))
        except ValueError:
            names.append(x509.DNSName(address))
    return names


def make_certificate(
    ca_key: ec.EllipticCurvePrivateKey,
    ca_cert: x509.Certificate,
    role: str,
    addresses: Sequence[str] = (),
    days: int = DEFAULT_DAYS,
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A certificate of ``role`` signed by the CA, with common name ``role``.

    The body's is a TLS server certificate (and a client one, should it ever connect out)
    whose subject alternative names are ``addresses`` (IP addresses or host names: TLS checks
    the address a brain connects to against them); the others are TLS client certificates.

    Raises:
        ValueError: an unknown role, or a body certificate without an address.
    """
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; known: {', '.join(ROLES)}")
    if role == "body" and not addresses:
        raise ValueError("the body's certificate needs the address(es) it is reached at")
    key = _new_key()
    start, end = _validity(days)
    usages = [ExtendedKeyUsageOID.CLIENT_AUTH]
    if role == "body":
        usages.insert(0, ExtendedKeyUsageOID.SERVER_AUTH)
    ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(role))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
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
            x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski),
            critical=False,
        )
    )
    # webpki ignores the common name: a server is matched by its subject alternative names,
    # and a client certificate needs one too to be well formed
    sans = _subject_alt_names(addresses) if role == "body" else [x509.DNSName(role)]
    builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    return key, builder.sign(ca_key, hashes.SHA256())


def _write(path: Path, data: bytes | str, private: bool = False) -> None:
    raw = data.encode() if isinstance(data, str) else data
    if private:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, _PRIVATE)
        with os.fdopen(fd, "wb") as f:
            f.write(raw)
        os.chmod(path, _PRIVATE)  # an existing file keeps its mode through O_CREAT
    else:
        path.write_bytes(raw)


def _pem_cert(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


# ----------------------------------------------------------------------------- zenoh files


def find_template() -> Path:
    """``zenoh/lan-secure.json5`` in the first configs folder that has it.

    Raises:
        ConfigError: no configs folder has it.
    """
    from robot_runtime.config import config_roots

    roots = config_roots()
    for root in roots:
        if (root / TEMPLATE).is_file():
            return root / TEMPLATE
    searched = ", ".join(str(r) for r in roots) or "no configs folder"
    raise ConfigError(str(TEMPLATE), "", None, f"template not found (searched {searched})")


def render_body_config(
    template: str, address: str, port: int, cert_dir: Path | str, prefix: str
) -> str:
    """The body's zenoh file: ``template`` (the text of ``lan-secure.json5``) with its
    placeholders ``<BODY_ADDRESS>``, ``<PORT>``, ``<CERT_DIR>`` and ``<PREFIX>`` replaced.

    Raises:
        ValueError: a placeholder is missing from the template (not the expected file).
    """
    missing = [p for p in PLACEHOLDERS if p not in template]
    if missing:
        raise ValueError(f"the template lacks the placeholder(s) {', '.join(missing)}")
    values = {
        "<BODY_ADDRESS>": _endpoint_host(address),
        "<PORT>": str(port),
        "<CERT_DIR>": _json_inner(str(cert_dir)),
        "<PREFIX>": prefix,
    }
    text = template
    for placeholder, value in values.items():
        text = text.replace(placeholder, value)
    return text


def connecting_config(
    role: str, endpoint: str, cert_dir: Path | str, password: str, lease_ms: int = 1000
) -> str:
    """The zenoh file of a connecting side (``brain`` or ``dashboard``): client mode (the
    body routes between its clients), no scouting, the body's ``tls/`` endpoint and its
    QUIC-datagram companion (one group: both links open), mutual TLS with its own
    certificate on both, its user name and password.  It declares no access-control list:
    the body filters what crosses the link."""
    if role not in CONNECTING:
        raise ValueError(f"a connecting side is brain or dashboard, not {role!r}")
    d = str(cert_dir)
    # the tls/ endpoint and its QUIC-datagram companion as one group: the client opens both
    # links (state and commands go on the datagram one, docs/deploy.md "Transport")
    group = {"strategy": "allOf", "locators": [endpoint, quic_companion(endpoint)]}
    config = {
        "mode": "client",
        "connect": {"endpoints": [group]},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "unicast": {"max_links": 2},
            "link": {
                "protocols": ["tls", "quic"],
                "tx": {"lease": lease_ms},
                "tls": {
                    "root_ca_certificate": f"{d}/ca.pem",
                    "connect_certificate": f"{d}/{role}.pem",
                    "connect_private_key": f"{d}/{role}-key.pem",
                    "enable_mtls": True,
                    "verify_name_on_connect": True,
                },
            },
            "auth": {"usrpwd": {"user": role, "password": password}},
        },
    }
    head = (
        f"// zenoh file of the {role}: written by robot_runtime.transport.certs "
        "(see docs/deploy.md)\n"
    )
    return head + json.dumps(config, indent=2) + "\n"


def quic_companion(endpoint: str) -> str:
    """The QUIC-datagram companion ``quic/H:P?rel=0`` of the body's ``tls/H:P`` endpoint."""
    proto, _, address = endpoint.partition("/")
    if proto != "tls":
        raise ValueError(f"{endpoint!r} is not a tls/ endpoint")
    return f"quic/{address}?rel=0"


def _endpoint_host(address: str) -> str:
    host = address.strip("[]")
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return address
    if ip.is_unspecified:
        raise ValueError(
            f"address {address!r} is every interface; give the body's own address "
            "(127.0.0.1 on one machine)"
        )
    return f"[{ip}]" if ip.version == 6 else str(ip)


def _json_inner(text: str) -> str:
    return json.dumps(text)[1:-1]


def _check_password(user: str, password: str) -> None:
    if not _USER.fullmatch(user):
        raise ValueError(f"user name {user!r}: letters, digits and _ - . only")
    if not password or any(c in password for c in ":\n\r"):
        raise ValueError(f"the password of {user!r} must be non-empty, without ':' or newlines")


def write_secure_set(
    out: Path,
    address: str,
    port: int = 7447,
    prefix: str | None = None,
    *,
    install_dir: Path | None = None,
    extra_names: Sequence[str] = (),
    days: int = DEFAULT_DAYS,
    passwords: Mapping[str, str] | None = None,
    template: Path | None = None,
    lease_ms: int = 1000,
) -> SecureSet:
    """Write the CA, the three certificates, the password file and the three zenoh files into
    ``out`` (created if needed; files there are overwritten).

    Args:
        out: the folder to write.
        address: the body's address on the LAN (an IP address or a host name), never
            ``0.0.0.0``/``::``; the body listens on ``tls/<address>:<port>``.
        port: the body's TCP port.
        prefix: the robot's key prefix (default ``robots/small14``).
        install_dir: where the folder will be on the machines that use it (the paths written
            into the zenoh files); default: ``out``, resolved.
        extra_names: more names or addresses the body is reached at (certificate only).
        days: validity of the certificates.
        passwords: a password for brain and/or dashboard; random ones (24 characters) for
            the others.
        template: the body's template (default :func:`find_template`).
        lease_ms: the connecting sides' liveliness lease (ms).

    Raises:
        ValueError: a bad address, port, password or template.
        ConfigError: a bad prefix, or the template not found.
    """
    if not 0 < port < 65536:
        raise ValueError(f"port {port} is not in 1..65535")
    prefix = check_prefix(prefix if prefix is not None else default_prefix(DEFAULT_ROBOT))
    host = _endpoint_host(address)
    endpoint = f"tls/{host}:{port}"
    pw = {role: secrets.token_urlsafe(18) for role in CONNECTING}
    for role, password in (passwords or {}).items():
        if role not in CONNECTING:
            raise ValueError(f"only brain and dashboard have passwords, not {role!r}")
        pw[role] = password
    for role, password in pw.items():
        _check_password(role, password)
    template_path = template if template is not None else find_template()
    template_text = template_path.read_text()

    out.mkdir(parents=True, exist_ok=True)
    cert_dir = (install_dir if install_dir is not None else out).resolve()
    body_text = render_body_config(template_text, address, port, cert_dir, prefix)

    ca_key, ca_cert = make_ca(days=days)
    _write(out / "ca.pem", _pem_cert(ca_cert))
    _write(out / "ca-key.pem", _pem_key(ca_key), private=True)
    for role in ROLES:
        names = [address, *extra_names] if role == "body" else []
        key, cert = make_certificate(ca_key, ca_cert, role, names, days)
        _write(out / f"{role}.pem", _pem_cert(cert))
        _write(out / f"{role}-key.pem", _pem_key(key), private=True)

    passwords_file = out / "passwords.txt"
    _write(passwords_file, "".join(f"{r}:{pw[r]}\n" for r in CONNECTING), private=True)
    configs = {"body": out / "body.json5"}
    _write(configs["body"], body_text, private=True)
    for role in CONNECTING:
        configs[role] = out / f"{role}.json5"
        text = connecting_config(role, endpoint, cert_dir, pw[role], lease_ms)
        _write(configs[role], text, private=True)
    return SecureSet(out, endpoint, prefix, out / "ca.pem", configs, passwords_file, pw)


# ---------------------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    """The command line of :func:`main`."""
    p = argparse.ArgumentParser(
        prog="robot-runtime zenoh-certs",
        description="Write the CA, certificates, password file and zenoh files of a robot's "
        "secure link (mutual TLS, user/password, access control); see docs/deploy.md.",
    )
    p.add_argument("--out", required=True, type=Path, help="folder to write (created)")
    p.add_argument(
        "--address",
        required=True,
        help="the body's address on the LAN (IP or host name; never 0.0.0.0)",
    )
    p.add_argument("--port", type=int, default=7447, help="the body's TCP port (7447)")
    p.add_argument("--robot", default=DEFAULT_ROBOT, help=f"robot name ({DEFAULT_ROBOT})")
    p.add_argument("--prefix", help="key prefix (default robots/<robot>)")
    p.add_argument(
        "--install-dir",
        type=Path,
        help="where the folder will be on the machines using it (paths in the zenoh files; "
        "default: --out)",
    )
    p.add_argument(
        "--name",
        action="append",
        default=[],
        dest="names",
        help="another address or host name of the body, for its certificate (repeatable)",
    )
    p.add_argument("--days", type=int, default=DEFAULT_DAYS, help="validity (825 days)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Write a secure set (see the module docstring); print what was written.

    Returns:
        0 on success, 2 on bad input (the reason on stderr).
    """
    args = build_parser().parse_args(argv)
    try:
        prefix = args.prefix if args.prefix is not None else default_prefix(args.robot)
        made = write_secure_set(
            args.out,
            args.address,
            args.port,
            prefix,
            install_dir=args.install_dir,
            extra_names=args.names,
            days=args.days,
        )
    except (ValueError, ConfigError, OSError) as exc:
        print(f"zenoh-certs: {exc}", file=sys.stderr)
        return 2
    d = made.folder
    print(
        f"wrote {d}: the body listens on {made.endpoint} and {quic_companion(made.endpoint)}, "
        f"key prefix {made.prefix}"
    )
    print(f"  body:      {d / 'body.json5'} + ca.pem body.pem body-key.pem passwords.txt")
    print(f"  brain:     {d / 'brain.json5'} + ca.pem brain.pem brain-key.pem")
    print(f"  dashboard: {d / 'dashboard.json5'} + ca.pem dashboard.pem dashboard-key.pem")
    print("  ca-key.pem signs more certificates: keep it off the robot")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
