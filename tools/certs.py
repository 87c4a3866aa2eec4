"""`swarm certs`: a swarm CA and one certificate per process, for Zenoh mutual TLS.

Zenoh's TLS link is rustls + webpki, which requires: X.509 v3; the peer name in
SubjectAltName (the common name is ignored for name checks); a CA certificate with
basicConstraints CA:true and keyCertSign; leaf certificates with CA:false and, when
extendedKeyUsage is present, serverAuth for listening and clientAuth for connecting
(every process may do both, so both are set); TLS 1.3 with mTLS. Zenoh reads private
keys as PKCS#1 RSA, PKCS#8 or SEC1 EC PEM, unencrypted; we write EC P-256 in PKCS#8.

The common name of each certificate is the process name ("agent-3", "plant", ...):
the Zenoh access-control rules (bus/security.py) match subjects by it.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

CA_NAME = "ca"
CA_COMMON_NAME = "swarm-ca"
ROUTER_NAME = "router"
DEFAULT_EXTRA_NAMES = ("plant", "leader", "recorder", "viewer", ROUTER_NAME)
DEFAULT_HOSTS = ("localhost", "127.0.0.1")
DEFAULT_DAYS = 365
# The CA outlives the leaves so leaves can be renewed (--reuse-ca) without redistributing it.
CA_DAYS_FACTOR = 5
# Tolerate small clock differences between machines at the start of validity.
BACKDATE = dt.timedelta(minutes=5)
ORGANIZATION = "swarm"


class CertsError(Exception):
    """A problem the user can fix (existing CA, bad names, unreadable CA)."""


def agent_name(agent_id: int) -> str:
    """Process name, certificate file stem and common name of agent ``agent_id``."""
    return f"agent-{agent_id}"


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write_private(path: Path, data: bytes) -> None:
    # Create with 0600 from the start so the key is never readable by others, whatever the umask.
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, data)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def _write_public(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def _cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _name(common_name: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, ORGANIZATION),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def _san(entries: Sequence[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for entry in dict.fromkeys(entries):  # keep order, drop duplicates
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(entry)))
        except ValueError:
            names.append(x509.DNSName(entry))
    return x509.SubjectAlternativeName(names)


def _make_ca(days: int) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = _new_key()
    now = dt.datetime.now(dt.UTC)
    public = key.public_key()
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(CA_COMMON_NAME))
        .issuer_name(_name(CA_COMMON_NAME))
        .public_key(public)
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - BACKDATE)
        .not_valid_after(now + dt.timedelta(days=days))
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


def make_leaf(
    ca_key: ec.EllipticCurvePrivateKey,
    ca_cert: x509.Certificate,
    common_name: str,
    hosts: Sequence[str] = DEFAULT_HOSTS,
    days: int = DEFAULT_DAYS,
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A key and a certificate for one process, signed by the CA, usable to listen and connect.

    The SubjectAltName holds the process name and ``hosts`` (DNS names or IP addresses the
    process can be reached at; clients check it against the address they connect to).
    """
    key = _new_key()
    now = dt.datetime.now(dt.UTC)
    public = key.public_key()
    ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(ca_cert.subject)
        .public_key(public)
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - BACKDATE)
        .not_valid_after(min(now + dt.timedelta(days=days), ca_cert.not_valid_after_utc))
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
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(_san([common_name, *hosts]), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(public), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski),
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def _load_ca(out_dir: Path) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    ca_pem, ca_key_path = out_dir / f"{CA_NAME}.pem", out_dir / f"{CA_NAME}.key"
    try:
        cert = x509.load_pem_x509_certificate(ca_pem.read_bytes())
        key = serialization.load_pem_private_key(ca_key_path.read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as exc:
        raise CertsError(f"cannot reuse the CA in {out_dir}: {exc}") from exc
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise CertsError(f"{ca_key_path} is not an EC key made by `swarm certs`")
    return key, cert


def _check_name(name: str) -> None:
    # The name becomes a file stem, a DNS SAN entry and an ACL subject.
    allowed = set("abcdefghijklmnopqrstuvwxyz0123456789-")
    if not name or not set(name) <= allowed or name.startswith("-") or name == CA_NAME:
        raise CertsError(f"bad process name {name!r}: use lowercase letters, digits and '-'")


def make_certs(
    out_dir: Path,
    agents: list[int],
    extra_names: Sequence[str] = DEFAULT_EXTRA_NAMES,
    days: int = DEFAULT_DAYS,
    hosts: Sequence[str] = DEFAULT_HOSTS,
    force: bool = False,
    reuse_ca: bool = False,
) -> list[Path]:
    """Write ca.pem/ca.key and NAME.pem/NAME.key per process into ``out_dir``; return the paths.

    Names are "agent-<id>" for each of ``agents`` plus ``extra_names``. An existing CA is
    never replaced unless ``force``; with ``reuse_ca`` it signs fresh process certificates
    (renewal, added agents) and is kept. Keys are written 0600.
    """
    if days < 1:
        raise CertsError("days must be >= 1")
    if force and reuse_ca:
        raise CertsError("--force (new CA) and --reuse-ca (keep the CA) exclude each other")
    for agent_id in agents:
        if isinstance(agent_id, bool) or not isinstance(agent_id, int) or agent_id < 1:
            raise CertsError(f"agent ids are integers >= 1, got {agent_id!r}")
    names = [agent_name(i) for i in dict.fromkeys(agents)] + list(dict.fromkeys(extra_names))
    for name in names:
        _check_name(name)
    if len(set(names)) != len(names):
        raise CertsError(f"duplicate process names in {names}")

    out_dir = Path(out_dir)
    ca_pem, ca_key_path = out_dir / f"{CA_NAME}.pem", out_dir / f"{CA_NAME}.key"
    ca_exists = ca_pem.exists() or ca_key_path.exists()
    if reuse_ca and not ca_exists:
        raise CertsError(f"--reuse-ca: no CA in {out_dir} (expected {ca_pem} and {ca_key_path})")
    if ca_exists and not (force or reuse_ca):
        raise CertsError(
            f"a CA already exists in {out_dir}; pass --reuse-ca to sign new process "
            "certificates with it, or --force to replace it (every process then needs the new "
            "ca.pem)"
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    os.chmod(out_dir, 0o700)

    written: list[Path] = []
    if reuse_ca:
        ca_key, ca_cert = _load_ca(out_dir)
    else:
        ca_key, ca_cert = _make_ca(days * CA_DAYS_FACTOR)
        _write_private(ca_key_path, _key_pem(ca_key))
        _write_public(ca_pem, _cert_pem(ca_cert))
        written += [ca_pem, ca_key_path]

    for name in names:
        key, cert = make_leaf(ca_key, ca_cert, name, hosts=hosts, days=days)
        key_path, cert_path = out_dir / f"{name}.key", out_dir / f"{name}.pem"
        _write_private(key_path, _key_pem(key))
        _write_public(cert_path, _cert_pem(cert))
        written += [cert_path, key_path]
    return written


def _parse_agents(text: str) -> list[int]:
    ids: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:  # a range "1-8"
            lo, _, hi = part.partition("-")
            try:
                ids.extend(range(int(lo), int(hi) + 1))
            except ValueError as exc:
                raise argparse.ArgumentTypeError(f"bad agent range {part!r}") from exc
            continue
        try:
            ids.append(int(part))
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"bad agent id {part!r}") from exc
    if not ids or min(ids) < 1:
        raise argparse.ArgumentTypeError("agent ids are integers >= 1, e.g. 1,2,3 or 1-4")
    return ids


def _parse_list(text: str) -> list[str]:
    return [p.strip() for p in text.split(",") if p.strip()]


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `certs` on a `swarm` subcommand parser; ``run`` is set as the handler."""
    parser = subparsers.add_parser(
        "certs",
        help="make a swarm CA and per-process certificates for --secure",
        description="Make a CA and one certificate per process (agent-<id>, plant, leader, "
        "recorder, viewer, router) for Zenoh mutual TLS with access control.",
    )
    configure_parser(parser)
    return parser


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dir", type=Path, help="output directory (created 0700)")
    parser.add_argument(
        "--agents", required=True, type=_parse_agents, help="agent ids, e.g. 1,2,3,4 or 1-4"
    )
    parser.add_argument(
        "--names",
        type=_parse_list,
        default=list(DEFAULT_EXTRA_NAMES),
        help="other processes (default: %(default)s)",
    )
    parser.add_argument(
        "--hosts",
        type=_parse_list,
        default=list(DEFAULT_HOSTS),
        help="DNS names / IPs in every certificate's SubjectAltName, i.e. where a listening "
        "process is reached (default: %(default)s)",
    )
    parser.add_argument("--days", type=int, default=DEFAULT_DAYS, help="validity of certificates")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--force", action="store_true", help="replace an existing CA")
    group.add_argument(
        "--reuse-ca", action="store_true", help="keep the existing CA, renew/add certificates"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run `swarm certs` from parsed arguments; 0 on success, 2 on a user error."""
    try:
        paths = make_certs(
            args.dir,
            args.agents,
            extra_names=args.names,
            days=args.days,
            hosts=args.hosts,
            force=args.force,
            reuse_ca=args.reuse_ca,
        )
    except (CertsError, OSError) as exc:
        print(f"swarm certs: error: {exc}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="swarm certs")
    configure_parser(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
