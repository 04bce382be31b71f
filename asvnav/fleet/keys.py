"""`asvnav fleet keys`: a fleet's certificate authority, node certificates and Zenoh configs.

    asvnav fleet keys init DIR [--vessels N]
    asvnav fleet keys issue DIR --role vessel --id 3 [--connect tls/10.0.0.1:7447]
    asvnav fleet keys issue DIR --role bridge --host 10.0.0.1 [--listen tls/10.0.0.1:7447]
    asvnav fleet keys issue DIR --role operator [--id alice]

`init` makes a certificate authority (``DIR/ca/ca.pem``, its key ``DIR/ca/ca.key``) and
``DIR/fleet.json`` (how many vessel ids the access control covers). `issue` makes one node's
folder ``DIR/<node>/`` (``vessel-3``, ``bridge``, ``operator-alice``) with ``ca.pem``,
``cert.pem``, ``key.pem`` and ``zenoh.json5``: a Zenoh config for ``--zenoh-config`` with
mutual TLS (links only over TLS, every node presents a certificate signed by the CA) and the
fleet's access control (`fleet_acl`). Copy that one folder to the node's host; the CA key
never leaves DIR.

Identities are the certificates' common names: ``asvnav-bridge``, ``asvnav-operator`` (every
operator) and ``asvnav-vessel-<id>``. Certificates and keys are made with the
``cryptography`` library (``pip install 'asvnav[secure]'``), needed only where keys are
issued: a node that is given its folder needs only the base install. The argparse part
(`add_keys_commands`) imports nothing beyond the standard library.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from asvnav.errors import UserError, printable
from asvnav.paths import FileMissing, FileRefused, read_regular_file

ROLES = ("vessel", "bridge", "operator")
#: Certificate common names: the identities the access control matches.
BRIDGE_CN = "asvnav-bridge"
OPERATOR_CN = "asvnav-operator"
VESSEL_CN_PREFIX = "asvnav-vessel-"
#: Default Zenoh mode per role: the bridge is the rendezvous router, the others connect.
DEFAULT_MODES = {"bridge": "router", "vessel": "client", "operator": "client"}
DEFAULT_ENDPOINT = "tls/127.0.0.1:7447"
FLEET_FILE = "fleet.json"
FLEET_FORMAT = 1
#: Vessel ids the access control covers by default (0..DEFAULT_VESSELS-1).
DEFAULT_VESSELS = 16
MAX_VESSELS = 4096
#: PEM files read back (the CA) are small; anything larger is refused before it is read.
PEM_MAX_BYTES = 64 * 1024
_NAME_RE = re.compile(r"[a-z0-9][a-z0-9\-]{0,31}")
_LABEL = r"[A-Za-z0-9]([A-Za-z0-9\-]{0,61}[A-Za-z0-9])?"
_HOST_RE = re.compile(rf"{_LABEL}(\.{_LABEL})*")

#: Every message kind of Zenoh 1.x's access control.
ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]


def vessel_cn(vessel: int) -> str:
    """The common name of vessel `vessel`'s certificate."""
    return f"{VESSEL_CN_PREFIX}{vessel}"


# ---------------------------------------------------------------------------------------
# Access control
# ---------------------------------------------------------------------------------------


def fleet_acl(n_vessels: int) -> dict[str, Any]:
    """The ``access_control`` block every node of a fleet carries (Zenoh 1.x ACL).

    Each node checks what reaches it over a link (ingress) against the identity at the
    other end of that link (the certificate's common name); anything not allowed is denied:
    - vessel i may put only its own action, declare subscribers only on its own observation
      and on the run's episode messages, serve (declare queryables on and reply to) only its
      own status and control, hold only its own liveliness token, and watch liveliness;
    - an operator may query every vessel's status and control, subscribe to anything of
      asvnav (watching) and watch liveliness; it publishes nothing;
    - the bridge (the simulator, also the rendezvous router) may do anything under asvnav/:
      it publishes observations and episode messages, and forwards what it let in.
    No one may touch anything outside ``asvnav/**``. What a node sends (egress) is not
    restricted beyond that: the checks are made where a message enters.
    """
    rules: list[dict[str, Any]] = [
        {"id": "bridge", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ALL_MESSAGES, "key_exprs": ["asvnav/**"]},
        {"id": "send-asvnav", "permission": "allow", "flows": ["egress"],
         "messages": ALL_MESSAGES, "key_exprs": ["asvnav/**"]},
        {"id": "operator-query", "permission": "allow", "flows": ["ingress"],
         "messages": ["query"],
         "key_exprs": ["asvnav/*/vessel/*/status", "asvnav/*/vessel/*/control/**"]},
        {"id": "watch", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": ["asvnav/**"]},
        {"id": "operator-subscribe", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber"], "key_exprs": ["asvnav/**"]},
    ]
    subjects: list[dict[str, Any]] = [
        {"id": "bridge", "cert_common_names": [BRIDGE_CN]},
        {"id": "operators", "cert_common_names": [OPERATOR_CN]},
    ]
    policies: list[dict[str, Any]] = [
        {"id": "bridge", "rules": ["bridge"], "subjects": ["bridge"]},
        {"id": "operators", "subjects": ["operators"],
         "rules": ["send-asvnav", "operator-query", "watch", "operator-subscribe"]},
    ]
    for i in range(n_vessels):
        own = f"asvnav/*/vessel/{i}"
        rules += [
            {"id": f"vessel-{i}-put", "permission": "allow", "flows": ["ingress"],
             "messages": ["put"], "key_exprs": [f"{own}/action"]},
            {"id": f"vessel-{i}-subscribe", "permission": "allow", "flows": ["ingress"],
             "messages": ["declare_subscriber"],
             "key_exprs": [f"{own}/obs", "asvnav/*/episode"]},
            {"id": f"vessel-{i}-serve", "permission": "allow", "flows": ["ingress"],
             "messages": ["declare_queryable", "reply"],
             "key_exprs": [f"{own}/status", f"{own}/control/**"]},
            {"id": f"vessel-{i}-alive", "permission": "allow", "flows": ["ingress"],
             "messages": ["liveliness_token"], "key_exprs": [f"{own}/alive"]},
        ]
        subjects.append({"id": f"vessel-{i}", "cert_common_names": [vessel_cn(i)]})
        policies.append({"id": f"vessel-{i}", "subjects": [f"vessel-{i}"],
                         "rules": ["send-asvnav", "watch", f"vessel-{i}-put",
                                   f"vessel-{i}-subscribe", f"vessel-{i}-serve",
                                   f"vessel-{i}-alive"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def node_config(n_vessels: int, mode: str, listen: Sequence[str],
                connect: Sequence[str]) -> dict[str, Any]:
    """A node's Zenoh config (as a dict): TLS-only links, mutual TLS, the fleet's ACL.

    Certificate paths are relative (``ca.pem``, ``cert.pem``, ``key.pem``); asvnav reads
    them relative to the config file (`asvnav.zenoh_session`).
    """
    tls = {"root_ca_certificate": "ca.pem",
           "listen_certificate": "cert.pem", "listen_private_key": "key.pem",
           "connect_certificate": "cert.pem", "connect_private_key": "key.pem",
           "enable_mtls": True, "verify_name_on_connect": True}
    return {
        "mode": mode,
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"protocols": ["tls"], "tls": tls}},
        "access_control": fleet_acl(n_vessels),
    }


# ---------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Fleet:
    """A fleet folder made by `init`: the CA and how many vessel ids the ACL covers."""

    root: Path
    vessels: int

    @property
    def ca_cert(self) -> Path:
        return self.root / "ca" / "ca.pem"

    @property
    def ca_key(self) -> Path:
        return self.root / "ca" / "ca.key"


def _write_new(path: Path, data: bytes, mode: int, overwrite: bool) -> None:
    """Write `data` to `path` with permissions `mode`; refuse an existing file unless
    `overwrite` (then it is replaced by a rename, never written in place)."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    if path.exists() and not overwrite:
        raise UserError(f"{path} exists (pass --force to replace it)")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _is_wildcard(host: str) -> bool:
    """True for an address that means "every interface" (0.0.0.0, ::, [::0], ...): no peer
    connects to it, so it is no name for a certificate."""
    try:
        return ipaddress.ip_address(host.strip("[]")).is_unspecified
    except ValueError:
        return False


def _read_small(path: Path, what: str, hint: str = "") -> bytes:
    """Read a small regular file (at most PEM_MAX_BYTES); UserError names `what` and `path`
    for anything else: missing, a directory, a FIFO (never blocks), a socket, a link loop,
    no permission, too large. Checked on the open descriptor (`paths.read_regular_file`)."""
    try:
        return read_regular_file(path, PEM_MAX_BYTES)
    except FileMissing:
        raise UserError(f"{what} not found: {path}{hint}") from None
    except FileRefused as exc:
        raise UserError(f"{what} {path}: {exc}") from None


def load_fleet(root: str | os.PathLike[str]) -> Fleet:
    """The fleet of folder `root` (made by `init`); UserError if it is not one."""
    path = Path(root)
    raw = _read_small(path / FLEET_FILE, "fleet file", " (run `asvnav fleet keys init` first)")
    try:
        body = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        raise UserError(f"{path / FLEET_FILE} is not valid JSON") from None
    vessels = body.get("vessels") if isinstance(body, dict) else None
    if (not isinstance(body, dict) or type(body.get("format")) is not int
            or body["format"] != FLEET_FORMAT
            or isinstance(vessels, bool) or not isinstance(vessels, int)
            or not 1 <= vessels <= MAX_VESSELS):
        raise UserError(f"{path / FLEET_FILE} is not an asvnav fleet file (format "
                        f"{FLEET_FORMAT}, vessels 1..{MAX_VESSELS})")
    return Fleet(path, vessels)


def _name(common_name: str) -> Any:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "asvnav fleet"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC).replace(microsecond=0)


def init_fleet(root: str | os.PathLike[str], vessels: int = DEFAULT_VESSELS,
               days: int = 3650, force: bool = False) -> tuple[Fleet, bool]:
    """Make (or keep) the fleet's CA under `root` and write ``fleet.json``.

    An existing CA is kept (only the vessel count changes) unless `force`, which makes a new
    one: every certificate issued before then stops being accepted. Returns the fleet and
    whether a new CA was made.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    if not 1 <= vessels <= MAX_VESSELS:
        raise UserError(f"--vessels must be 1..{MAX_VESSELS}, got {vessels}")
    fleet = Fleet(Path(root), vessels)
    (fleet.root / "ca").mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(fleet.root / "ca", 0o700)
    made = force or not (fleet.ca_cert.exists() and fleet.ca_key.exists())
    if made:
        key = ec.generate_private_key(ec.SECP256R1())
        name = _name(f"asvnav fleet CA {os.urandom(4).hex()}")
        now = _now()
        cert = (
            x509.CertificateBuilder()
            .subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(
                digital_signature=False, content_commitment=False, key_encipherment=False,
                data_encipherment=False, key_agreement=False, key_cert_sign=True,
                crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                           critical=False)
            .sign(key, hashes.SHA256())
        )
        _write_new(fleet.ca_key, key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption()), 0o600, overwrite=True)
        _write_new(fleet.ca_cert, cert.public_bytes(serialization.Encoding.PEM), 0o644,
                   overwrite=True)
    _write_new(fleet.root / FLEET_FILE,
               (json.dumps({"format": FLEET_FORMAT, "vessels": vessels}, indent=2) + "\n")
               .encode(), 0o644, overwrite=True)
    return fleet, made


def _load_ca(fleet: Fleet) -> tuple[Any, Any]:
    """The fleet's CA certificate and key. UserError unless they are a CA certificate
    (basic constraints CA) and the EC key of that certificate, as `init` makes them."""
    from cryptography import x509
    from cryptography.exceptions import UnsupportedAlgorithm
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    cert_pem = _read_small(fleet.ca_cert, "CA certificate")
    key_pem = _read_small(fleet.ca_key, "CA key")
    remake = (f" (`asvnav fleet keys init {fleet.root} --force` makes a new CA; every "
              "certificate issued before then stops being accepted)")
    try:
        cert = x509.load_pem_x509_certificate(cert_pem)
        key = serialization.load_pem_private_key(key_pem, password=None)
        is_ca = cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        cert_key = cert.public_key()
        cert.subject.rfc4514_string()  # parsed when first used: here, not while issuing
        expires = cert.not_valid_after_utc
    except x509.ExtensionNotFound:
        is_ca, cert_key, expires = False, None, None
    except (ValueError, TypeError, UnsupportedAlgorithm, x509.InvalidVersion,
            x509.DuplicateExtension, x509.UnsupportedGeneralNameType) as exc:
        raise UserError(f"cannot read the fleet's CA in {fleet.root / 'ca'}: "
                        f"{printable(exc, 300)}{remake}") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise UserError(f"{fleet.ca_key} is not an EC key made by `asvnav fleet keys init`"
                        f"{remake}")
    if not is_ca:
        raise UserError(f"{fleet.ca_cert} is not a CA certificate{remake}")
    if cert_key != key.public_key():
        raise UserError(f"{fleet.ca_key} is not the key of the CA certificate "
                        f"{fleet.ca_cert}{remake}")
    if expires is not None and expires <= _now():
        raise UserError(f"the fleet's CA {fleet.ca_cert} expired on {expires:%Y-%m-%d}{remake}")
    return cert, key


def _san(hosts: Sequence[str]) -> list[Any]:
    from cryptography import x509

    names: list[Any] = [x509.DNSName("localhost"),
                        x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
                        x509.IPAddress(ipaddress.ip_address("::1"))]
    for host in hosts:
        try:
            entry: Any = x509.IPAddress(ipaddress.ip_address(host))
        except ValueError:
            if _HOST_RE.fullmatch(host) is None or len(host) > 253:
                raise UserError(f"invalid host {host!r}: expected an IP address or a DNS "
                                "name") from None
            entry = x509.DNSName(host.lower())
        if entry not in names:
            names.append(entry)
    return names


def endpoint_host(endpoint: str) -> str | None:
    """The host part of ``proto/host:port`` (brackets of an IPv6 address removed)."""
    _, _, address = endpoint.partition("/")
    address = address.split("#", 1)[0]
    host, sep, _port = address.rpartition(":")
    if not sep:
        return None
    host = host.strip("[]")
    return host or None


def _check_tls_endpoint(endpoint: str) -> str:
    proto, sep, address = endpoint.partition("/")
    if proto != "tls" or not sep or not address or any(c.isspace() for c in endpoint):
        raise UserError(f"invalid endpoint {endpoint!r}: a fleet's links are TLS, e.g. "
                        f"{DEFAULT_ENDPOINT}")
    return endpoint


@dataclass(frozen=True)
class Issued:
    """What `issue` wrote."""

    folder: Path
    common_name: str
    config: Path


def issue(root: str | os.PathLike[str], role: str, node_id: str | int | None = None,
          hosts: Sequence[str] = (), listen: Sequence[str] | None = None,
          connect: Sequence[str] | None = None, mode: str | None = None,
          days: int = 365, force: bool = False) -> Issued:
    """Issue one node's key, certificate and Zenoh config into ``<root>/<node>/``.

    role: vessel (node_id = its vessel id), bridge, or operator (node_id = a name, default
    "0"). hosts: names or addresses the node is reached at (added to the certificate's
    subject alternative names, besides localhost). listen/connect: the config's endpoints
    (default: the bridge listens on tls/127.0.0.1:7447, the others connect there; a
    command's --listen/--connect override them at run time).
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    if role not in ROLES:
        raise UserError(f"invalid role {role!r}; choose one of {', '.join(ROLES)}")
    fleet = load_fleet(root)
    if role == "vessel":
        if node_id is None:
            raise UserError("--role vessel needs --id N (the vessel id)")
        try:
            vessel = int(str(node_id), 10)
        except ValueError:
            raise UserError(f"vessel --id must be an integer, got {node_id!r}") from None
        if not 0 <= vessel < fleet.vessels:
            raise UserError(f"vessel id {vessel} is outside this fleet's 0..{fleet.vessels - 1}"
                            f" (raise it with `asvnav fleet keys init {fleet.root} --vessels N`,"
                            " which keeps the CA, then issue the configs again)")
        cn, folder_name = vessel_cn(vessel), f"vessel-{vessel}"
    elif role == "bridge":
        if node_id is not None:
            raise UserError("--role bridge takes no --id")
        cn, folder_name = BRIDGE_CN, "bridge"
    else:
        name = "0" if node_id is None else str(node_id)
        if _NAME_RE.fullmatch(name) is None:
            raise UserError(f"invalid operator --id {name!r}: 1..32 of [a-z0-9-]")
        cn, folder_name = OPERATOR_CN, f"operator-{name}"
    mode = mode or DEFAULT_MODES[role]
    if mode not in ("peer", "client", "router"):
        raise UserError(f"invalid mode {mode!r}")
    if listen is None:
        listen = [DEFAULT_ENDPOINT] if mode == "router" else []
    if connect is None:
        connect = [] if mode == "router" else [DEFAULT_ENDPOINT]
    listen = [_check_tls_endpoint(e) for e in listen]
    connect = [_check_tls_endpoint(e) for e in connect]
    if mode == "client" and listen:
        raise UserError("a client does not listen: drop --listen or choose --zenoh-mode peer")
    all_hosts = list(hosts)
    for e in listen:  # a listener must be reachable under the name it listens on
        host = endpoint_host(e)
        if host is not None and not _is_wildcard(host):
            all_hosts.append(host)

    ca_cert, ca_key = _load_ca(fleet)
    key = ec.generate_private_key(ec.SECP256R1())
    now = _now()
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(cn)).issuer_name(ca_cert.subject).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(min(now + dt.timedelta(days=days), ca_cert.not_valid_after_utc))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(
            digital_signature=True, content_commitment=False, key_encipherment=False,
            data_encipherment=False, key_agreement=False, key_cert_sign=False,
            crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                              ExtendedKeyUsageOID.CLIENT_AUTH]),
                       critical=False)
        .add_extension(x509.SubjectAlternativeName(_san(all_hosts)), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                       critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
            ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    folder = fleet.root / folder_name
    folder.mkdir(mode=0o700, exist_ok=True)
    os.chmod(folder, 0o700)
    if not force and any(folder.iterdir()):
        raise UserError(f"{folder} already holds files (pass --force to issue it again)")
    config = node_config(fleet.vessels, mode, listen, connect)
    header = (f"// asvnav fleet node {folder_name} (certificate CN {cn}), written by "
              "`asvnav fleet keys issue`.\n// Use: --zenoh-config zenoh.json5. Certificate "
              "paths are relative to this file's folder.\n")
    _write_new(folder / "key.pem", key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption()), 0o600, overwrite=True)
    _write_new(folder / "cert.pem", cert.public_bytes(serialization.Encoding.PEM), 0o644,
               overwrite=True)
    _write_new(folder / "ca.pem", ca_cert.public_bytes(serialization.Encoding.PEM), 0o644,
               overwrite=True)
    _write_new(folder / "zenoh.json5", (header + json.dumps(config, indent=2) + "\n").encode(),
               0o644, overwrite=True)
    return Issued(folder, cn, folder / "zenoh.json5")


# ---------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------


def add_keys_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``keys`` (with ``init`` and ``issue``) to the subparsers of ``asvnav fleet``."""
    from asvnav.argtypes import positive_int, validity_days

    help_ = "a fleet's certificate authority, node certificates and secure Zenoh configs"
    p = sub.add_parser("keys", help=help_, description=help_ + ". See docs/security.md.")
    p.set_defaults(func=None, _group_parser=p)
    keys = p.add_subparsers(dest="keys_command", metavar="SUBCOMMAND")

    p = keys.add_parser(
        "init", help="make the fleet's certificate authority in DIR",
        description="Make a certificate authority (DIR/ca/ca.pem and its key DIR/ca/ca.key, "
        "readable by you only) and DIR/fleet.json, which says how many vessel ids (0..N-1) the "
        "access control of the configs issued later covers. Run again on the same DIR to "
        "change --vessels: the CA is kept (issue the configs again afterwards). Needs the "
        "`cryptography` package (pip install 'asvnav[secure]').",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example:\n  asvnav fleet keys init fleet --vessels 7\n")
    p.add_argument("dir", metavar="DIR", help="the fleet's folder (created if needed)")
    p.add_argument("--vessels", type=positive_int, default=DEFAULT_VESSELS,
                   help=f"vessel ids 0..N-1 covered by the access control "
                   f"(default {DEFAULT_VESSELS})")
    p.add_argument("--days", type=validity_days, default=3650,
                   help="validity of the CA in days, at most 36500 (default 3650)")
    p.add_argument("--force", action="store_true",
                   help="make a new CA even if DIR has one (every issued certificate stops "
                   "being accepted)")
    p.set_defaults(func=_cmd_init)

    p = keys.add_parser(
        "issue", help="issue one node's certificate, key and Zenoh config",
        description="Issue a node's key and certificate (signed by the fleet's CA) and write "
        "DIR/<node>/ with ca.pem, cert.pem, key.pem (readable by you only) and zenoh.json5, "
        "the config every asvnav command takes with --zenoh-config: links over TLS only, "
        "mutual TLS, and the fleet's access control (vessel N may publish only its own "
        "action and liveliness and serve only its own status and control; only the bridge "
        "publishes observations and episode messages; only an operator queries control). "
        "Copy the node's folder to its host. <node> is vessel-N, bridge or operator-ID.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n"
        "  asvnav fleet keys issue fleet --role bridge --listen tls/10.0.0.1:7447\n"
        "  asvnav fleet keys issue fleet --role vessel --id 3 --connect tls/10.0.0.1:7447\n"
        "  asvnav fleet keys issue fleet --role operator --id alice "
        "--connect tls/10.0.0.1:7447\n")
    p.add_argument("dir", metavar="DIR", help="the fleet's folder (made by `keys init`)")
    p.add_argument("--role", required=True, choices=ROLES, help="what the node is")
    p.add_argument("--id", dest="node_id", default=None, metavar="ID",
                   help="vessel: its vessel id (required); operator: a name (default 0)")
    p.add_argument("--host", action="append", default=[], metavar="H",
                   help="an address or DNS name the node is reached at (repeatable; "
                   "localhost and 127.0.0.1 are always in; a --listen host is added)")
    p.add_argument("--zenoh-mode", dest="mode", choices=("peer", "client", "router"),
                   default=None, help="Zenoh mode written (default: bridge router, others "
                   "client)")
    p.add_argument("--mode", dest="mode", choices=("peer", "client", "router"),
                   help=argparse.SUPPRESS)  # the old name of --zenoh-mode
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="tls/HOST:PORT to listen on (default: bridge tls/127.0.0.1:7447, "
                   "others none)")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="tls/HOST:PORT to connect to (default: tls/127.0.0.1:7447, bridge none)")
    p.add_argument("--days", type=validity_days, default=365,
                   help="validity of the certificate in days, at most 36500 (default 365)")
    p.add_argument("--force", action="store_true", help="issue the node again (new key)")
    p.set_defaults(func=_cmd_issue)


def _cmd_init(args: argparse.Namespace) -> int:
    fleet, made = init_fleet(args.dir, vessels=args.vessels, days=args.days, force=args.force)
    print(f"{'made a new' if made else 'kept the'} CA in {fleet.root / 'ca'}; access control "
          f"for vessel ids 0..{fleet.vessels - 1} ({fleet.root / FLEET_FILE})")
    print(f"keep {fleet.ca_key} secret; next: asvnav fleet keys issue {fleet.root} "
          "--role bridge|vessel|operator ...")
    return 0


def _cmd_issue(args: argparse.Namespace) -> int:
    out = issue(args.dir, args.role, args.node_id, hosts=args.host, listen=args.listen,
                connect=args.connect, mode=args.mode, days=args.days, force=args.force)
    print(f"issued {out.common_name}: {out.folder}/ (key.pem is secret)")
    print(f"use: --zenoh-config {out.config}")
    return 0
