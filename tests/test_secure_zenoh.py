"""Secure by configuration: loopback defaults, and a fleet with mutual TLS and access control.

Everything runs over real Zenoh sessions on loopback (tls/127.0.0.1:<free port>, no multicast
scouting) with real certificates made by `asvnav fleet keys`, and real `asvnav vessel`,
`asvnav sim run` and `asvnav demo` processes where the runtime is what is under test.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from asvnav import protocol as P
from asvnav.cli import main
from asvnav.errors import UserError
from asvnav.fleet import keys
from asvnav.sim_bridge.processes import VesselFleet, free_tcp_port, vessel_command
from asvnav.sim_bridge.replay import read_run
from asvnav.zenoh_session import build_config, effective_settings, open_session

PY = sys.executable


def wait_for(predicate, timeout: float = 10.0, what: str = "condition") -> None:
    """Poll `predicate` until it is true, or fail after `timeout` seconds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def action_bytes(run: str, vessel: int, step: int) -> bytes:
    return P.encode_action(run, vessel, 0, step, 4, "forged", t_obs_sent_ns=0,
                           t_obs_recv_ns=0, decision_latency_s=0.0)


@pytest.fixture(scope="module")
def fleet_dir(tmp_path_factory) -> tuple[Path, str]:
    """A fleet (4 vessel ids) with a bridge listening on a free loopback TLS port, vessels
    0 and 3, and an operator; returns the folder and the endpoint."""
    root = tmp_path_factory.mktemp("fleet")
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    keys.init_fleet(root, vessels=4)
    keys.issue(root, "bridge", listen=[endpoint])
    for v in (0, 1, 2, 3):
        keys.issue(root, "vessel", v, connect=[endpoint])
    keys.issue(root, "operator", connect=[endpoint])
    return root, endpoint


@pytest.fixture()
def bridge(fleet_dir):
    """An open session with the bridge's identity (the router of the fleet)."""
    root, _ = fleet_dir
    session = open_session(build_config(root / "bridge" / "zenoh.json5"))
    yield session
    session.close()


def open_as(root: Path, node: str) -> zenoh.Session:
    return open_session(build_config(root / node / "zenoh.json5"))


# ---------------------------------------------------------------------------------------
# Safe defaults
# ---------------------------------------------------------------------------------------


def _listening_addresses() -> set[str]:
    """Local addresses of the TCP sockets this process listens on (from /proc)."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as fh:
            for line in list(fh)[1:]:
                cols = line.split()
                if cols[3] == "0A" and cols[9] in inodes:  # LISTEN
                    found.add(cols[1].rsplit(":", 1)[0])
    return found


LOOPBACK_HEX = {"0100007F", "00000000000000000000000001000000"}


def test_default_session_listens_on_loopback_only():
    before = _listening_addresses()
    with open_session(build_config()):
        new = _listening_addresses() - before
        assert new, "the session listens on nothing"
        assert new <= LOOPBACK_HEX, f"listening beyond loopback: {new}"
    settings_ = effective_settings(build_config())
    assert settings_["listen"] == ["tcp/127.0.0.1:0"]
    assert settings_["multicast_scouting"] is False


def test_router_default_is_loopback_and_explicit_listen_wins(tmp_path):
    assert effective_settings(build_config(mode="router"))["listen"] == ["tcp/127.0.0.1:7447"]
    assert effective_settings(build_config(mode="client"))["listen"] == []
    s = effective_settings(build_config(listen=["tcp/192.0.2.1:7447"]))
    assert s["listen"] == ["tcp/192.0.2.1:7447"]
    f = tmp_path / "z.json5"
    f.write_text('{ listen: { endpoints: ["tcp/192.0.2.2:7447"] } }')
    assert effective_settings(build_config(f))["listen"] == ["tcp/192.0.2.2:7447"]


def test_multicast_scouting_only_when_asked(tmp_path):
    assert effective_settings(build_config())["multicast_scouting"] is False
    assert effective_settings(build_config(multicast_scouting=True))["multicast_scouting"]
    on = tmp_path / "on.json5"
    on.write_text("{ scouting: { multicast: { enabled: true } } }")
    off = tmp_path / "off.json5"
    off.write_text("{ scouting: { multicast: { enabled: false } } }")
    assert effective_settings(build_config(on))["multicast_scouting"] is True
    assert effective_settings(build_config(on, multicast_scouting=False))[
        "multicast_scouting"] is False
    assert effective_settings(build_config(off))["multicast_scouting"] is False


def test_zenoh_config_file_must_be_a_small_regular_file(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(UserError, match="not a regular file"):
        build_config(fifo)
    big = tmp_path / "big.json5"
    big.write_bytes(b" " * (2 << 20))
    with pytest.raises(UserError, match="too large"):
        build_config(big)


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=st.text(max_size=300) | st.sampled_from([
    "{", "{ mode: 3 }", '{ listen: { endpoints: "x" } }', "[]", "null",
    '{ transport: { link: { tls: { root_ca_certificate: 5 } } } }',
    '{ access_control: { enabled: true, rules: [{}] } }', "\x00", "{ mode: \"\ud800\" }"]))
def test_fuzz_zenoh_config_files_give_only_user_errors(tmp_path, text):
    f = tmp_path / "fuzz.json5"
    f.write_bytes(text.encode("utf-8", "surrogatepass"))
    try:
        effective_settings(build_config(f))
    except UserError:
        pass


@settings(max_examples=80, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.text(min_size=1, max_size=60) | st.sampled_from(
    ["a\udcff.json5", "b\ud800", "bad\n\x1b[2J.json5", "x\x00y", "." * 300]),
    make=st.sampled_from(
    ["none", "file", "dir", "fifo"]), absolute=st.sampled_from(
    [None, "/dev/zero", "/dev/null", "/proc/self/mem", "/", "/nonexistent/x.json5"]))
def test_fuzz_zenoh_config_env_paths_give_only_user_errors(tmp_path, monkeypatch, name,
                                                           make, absolute):
    """ZENOH_CONFIG (or --zenoh-config) naming anything: a name with control characters,
    a lone surrogate (as os.environ decodes bytes it cannot) or a NUL, a directory, a FIFO,
    a device. Only UserError, as one printable line; a FIFO is never opened (it would
    block)."""
    import argparse

    from asvnav.errors import error_text
    from asvnav.zenoh_session import config_file_from_args

    path = absolute
    if path is None:
        import tempfile  # a new folder per example: a FIFO left by one would block the next

        path = os.path.join(tempfile.mkdtemp(dir=tmp_path), name.replace("/", "_"))
        try:
            if make == "file":
                with open(path, "wb") as fh:
                    fh.write(b"{ mode: 'peer' }")
            elif make == "dir":
                os.mkdir(path)
            elif make == "fifo":
                os.mkfifo(path)
        except (OSError, ValueError, UnicodeEncodeError):  # a name the file system refuses
            pass
    args = argparse.Namespace(zenoh_config=None)
    try:
        monkeypatch.setenv("ZENOH_CONFIG", path)
    except (ValueError, UnicodeEncodeError):  # no environment can hold it: the option can
        args.zenoh_config = path
    chosen = config_file_from_args(args)
    assert chosen == path
    try:
        build_config(chosen)
    except UserError as exc:
        text = error_text(exc)
        assert text.isprintable() and "\n" not in text, text


# ---------------------------------------------------------------------------------------
# Keys and configs
# ---------------------------------------------------------------------------------------


def test_issued_files_chain_to_the_ca_with_the_right_identity(fleet_dir):
    root, endpoint = fleet_dir
    ca = x509.load_pem_x509_certificate((root / "ca" / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for node, cn in [("bridge", "asvnav-bridge"), ("vessel-3", "asvnav-vessel-3"),
                     ("operator-0", "asvnav-operator")]:
        folder = root / node
        cert = x509.load_pem_x509_certificate((folder / "cert.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == cn
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        assert (folder / "key.pem").stat().st_mode & 0o077 == 0
        text = (folder / "zenoh.json5").read_text()
        assert "key.pem" in text and "BEGIN" not in text  # a path, not the key itself
    assert (root / "ca" / "ca.key").stat().st_mode & 0o077 == 0
    assert not any((root / n / "ca.key").exists() for n in ("bridge", "vessel-3"))
    s = effective_settings(build_config(root / "vessel-3" / "zenoh.json5"))
    assert s["tls"] and s["mtls"] and s["access_control"]
    assert s["protocols"] == ["tls"] and s["connect"] == [endpoint] and s["mode"] == "client"
    assert s["access_control_default"] == "deny" and s["multicast_scouting"] is False


def test_issue_refuses_bad_requests(fleet_dir, tmp_path, capsys):
    root, _ = fleet_dir
    with pytest.raises(UserError, match="outside this fleet"):
        keys.issue(root, "vessel", 4)
    with pytest.raises(UserError, match="already holds"):
        keys.issue(root, "vessel", 3)
    with pytest.raises(UserError, match="needs --id"):
        keys.issue(root, "vessel")
    with pytest.raises(UserError, match="invalid host"):
        keys.issue(root, "operator", "x", hosts=["bad host!"])
    with pytest.raises(UserError, match="TLS"):
        keys.issue(root, "operator", "y", connect=["tcp/127.0.0.1:7447"])
    with pytest.raises(UserError, match="init"):
        keys.issue(tmp_path / "nothing", "bridge")
    assert main(["fleet", "keys", "issue", str(root), "--role", "vessel", "--id", "99"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "outside this fleet" in err


def test_issue_names_the_hosts_and_bounds_the_validity(tmp_path, capsys):
    """`issue --host/--listen` put every name and address in the certificate's subject
    alternative names; `--days` sets its expiry, never past the CA's; `--force` replaces the
    key and certificate, which still chain to the CA."""
    import datetime as dt
    import ipaddress

    assert main(["fleet", "keys", "init", str(tmp_path), "--vessels", "2", "--days",
                 "100"]) == 0
    ca = x509.load_pem_x509_certificate((tmp_path / "ca" / "ca.pem").read_bytes())
    now = dt.datetime.now(dt.UTC)
    assert abs(ca.not_valid_after_utc - (now + dt.timedelta(days=100))) < dt.timedelta(hours=1)
    argv = ["fleet", "keys", "issue", str(tmp_path), "--role", "bridge", "--host",
            "10.0.0.5", "--host", "bridge.fleet.example", "--listen", "tls/10.0.0.6:7447"]
    assert main([*argv, "--days", "30"]) == 0
    cert_path = tmp_path / "bridge" / "cert.pem"
    cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {ipaddress.ip_address("10.0.0.5"), ipaddress.ip_address("10.0.0.6")} <= set(
        san.get_values_for_type(x509.IPAddress))
    assert {"bridge.fleet.example", "localhost"} <= set(san.get_values_for_type(x509.DNSName))
    assert abs(cert.not_valid_after_utc - (now + dt.timedelta(days=30))) < dt.timedelta(hours=1)
    # longer than the CA: cut to the CA's own end
    key_before = (tmp_path / "bridge" / "key.pem").read_bytes()
    assert main([*argv, "--days", "400"]) == 2
    assert "already holds" in capsys.readouterr().err
    assert main([*argv, "--days", "400", "--force"]) == 0
    forced = x509.load_pem_x509_certificate(cert_path.read_bytes())
    assert forced.not_valid_after_utc == ca.not_valid_after_utc
    assert (tmp_path / "bridge" / "key.pem").read_bytes() != key_before
    assert forced.serial_number != cert.serial_number
    forced.verify_directly_issued_by(ca)


@pytest.mark.parametrize("listen", ["tls/0.0.0.0:7447", "tls/[::]:7447", "tls/[::0]:7447",
                                    "tls/[0:0:0:0:0:0:0:0]:7447"])
def test_a_wildcard_listen_address_is_not_a_name_of_the_certificate(tmp_path, listen):
    """A listener on every interface has no address a peer connects to: the certificate
    names only the given hosts and loopback, whatever spelling the wildcard has ([::0] and
    the long form went into it)."""
    import ipaddress

    assert main(["fleet", "keys", "init", str(tmp_path), "--vessels", "2"]) == 0
    assert main(["fleet", "keys", "issue", str(tmp_path), "--role", "bridge", "--host",
                 "10.0.0.5", "--listen", listen]) == 0
    cert = x509.load_pem_x509_certificate((tmp_path / "bridge" / "cert.pem").read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    ips = set(san.get_values_for_type(x509.IPAddress))
    assert ipaddress.ip_address("10.0.0.5") in ips
    assert not any(ip.is_unspecified for ip in ips), ips


def test_init_keeps_the_ca_and_changes_the_vessel_count(tmp_path):
    keys.init_fleet(tmp_path, vessels=2)
    ca = (tmp_path / "ca" / "ca.pem").read_bytes()
    fleet, made = keys.init_fleet(tmp_path, vessels=9)
    assert not made and fleet.vessels == 9 and (tmp_path / "ca" / "ca.pem").read_bytes() == ca
    assert keys.load_fleet(tmp_path).vessels == 9
    _, made = keys.init_fleet(tmp_path, vessels=9, force=True)
    assert made and (tmp_path / "ca" / "ca.pem").read_bytes() != ca


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(raw=st.binary(max_size=200) | st.builds(
    lambda v: json.dumps(v).encode(),
    st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                 lambda c: st.lists(c, max_size=4) | st.dictionaries(
                     st.sampled_from(["format", "vessels", "x"]), c, max_size=3),
                 max_leaves=12)))
def test_fuzz_fleet_file_gives_only_user_errors(tmp_path, raw):
    (tmp_path / keys.FLEET_FILE).write_bytes(raw)
    try:
        fleet = keys.load_fleet(tmp_path)
    except UserError:
        return
    assert 1 <= fleet.vessels <= keys.MAX_VESSELS


@pytest.fixture(scope="module")
def real_ca(tmp_path_factory) -> dict[str, bytes]:
    """The PEM files of a real fleet CA, and of a key and a certificate that are not one
    (an RSA key; a vessel's certificate), for the fuzz test to mutate."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import rsa

    root = tmp_path_factory.mktemp("real_ca")
    fleet, _ = keys.init_fleet(root, vessels=2)
    issued = keys.issue(root, "vessel", 0)
    rsa_key = rsa.generate_private_key(public_exponent=65537, key_size=1024)
    return {"cert": fleet.ca_cert.read_bytes(), "key": fleet.ca_key.read_bytes(),
            "vessel_cert": (issued.folder / "cert.pem").read_bytes(),
            "rsa_key": rsa_key.private_bytes(serialization.Encoding.PEM,
                                             serialization.PrivateFormat.PKCS8,
                                             serialization.NoEncryption())}


def _mutated_pem(draw: st.DrawFn, real: bytes) -> bytes:
    """`real` cut, with a byte changed, a line dropped or repeated, or base64 garbled."""
    how = draw(st.sampled_from(["cut", "flip", "drop", "repeat", "body"]))
    if how == "cut":
        return real[: draw(st.integers(0, len(real)))]
    if how == "flip":
        i = draw(st.integers(0, len(real) - 1))
        return real[:i] + bytes([real[i] ^ draw(st.integers(1, 255))]) + real[i + 1:]
    lines = real.split(b"\n")
    i = draw(st.integers(1, max(1, len(lines) - 3)))
    if how == "drop":
        return b"\n".join(lines[:i] + lines[i + 1:])
    if how == "repeat":
        return b"\n".join(lines[:i] + [lines[i]] * draw(st.integers(2, 5)) + lines[i:])
    return b"\n".join([lines[0], draw(st.binary(max_size=120)), *lines[-2:]])


@st.composite
def hostile_ca_files(draw: st.DrawFn, real: dict[str, bytes]) -> tuple[bytes, bytes]:
    """(CA certificate, CA key) file contents: one or both hostile."""
    def one(kind: str) -> bytes:
        return draw(st.one_of(
            st.just(real[kind]), st.binary(max_size=300),
            st.builds(lambda b: _mutated_pem(draw, b), st.just(real[kind])),
            st.just(real["vessel_cert"] if kind == "cert" else real["rsa_key"]),
            st.just(real["key"] if kind == "cert" else real["cert"])))
    return one("cert"), one("key")


@settings(max_examples=80, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_ca_files_give_only_user_errors(tmp_path_factory, real_ca, data):
    """Hostile CA certificate and key files (garbage, cut or garbled PEM, a vessel's
    certificate or an RSA key in their place): issuing a node's files raises only UserError,
    whose text the CLI prints as one line; when it succeeds, the node chains to that CA."""
    from asvnav.errors import error_text

    cert, key = data.draw(hostile_ca_files(real_ca))
    root = tmp_path_factory.mktemp("hostile_ca")
    fleet, _ = keys.init_fleet(root, vessels=2)
    fleet.ca_cert.write_bytes(cert)
    fleet.ca_key.write_bytes(key)
    try:
        issued = keys.issue(root, "vessel", 1)
    except UserError as exc:
        text = error_text(exc)
        assert text.isprintable() and len(text) <= 2000, text
        return
    ca = x509.load_pem_x509_certificate(cert)
    node = x509.load_pem_x509_certificate((issued.folder / "cert.pem").read_bytes())
    node.verify_directly_issued_by(ca)


@pytest.mark.parametrize("cert, key, message", [
    ("cert", "key", None),
    ("vessel_cert", "key", "is not a CA certificate"),
    ("cert", "rsa_key", "is not an EC key"),
    ("key", "cert", "cannot read the fleet's CA"),
])
def test_issue_checks_the_ca_is_a_ca_with_its_own_key(tmp_path, real_ca, cert, key, message):
    """A vessel's certificate in the CA's place, with the CA's key, used to issue
    certificates that chain to nothing; a foreign key too. Both are refused."""
    fleet, _ = keys.init_fleet(tmp_path, vessels=2)
    fleet.ca_cert.write_bytes(real_ca[cert])
    fleet.ca_key.write_bytes(real_ca[key])
    if message is None:
        issued = keys.issue(tmp_path, "vessel", 1)
        node = x509.load_pem_x509_certificate((issued.folder / "cert.pem").read_bytes())
        node.verify_directly_issued_by(x509.load_pem_x509_certificate(real_ca["cert"]))
        return
    with pytest.raises(UserError, match=message):
        keys.issue(tmp_path, "vessel", 1)
    other, _ = keys.init_fleet(tmp_path / "other", vessels=2)
    fleet.ca_cert.write_bytes(other.ca_cert.read_bytes())  # another fleet's CA, our key
    fleet.ca_key.write_bytes(real_ca["key"])
    with pytest.raises(UserError, match="is not the key of the CA certificate"):
        keys.issue(tmp_path, "vessel", 1)


def test_issue_refuses_an_expired_ca(tmp_path):
    """An expired CA is named, not passed to the certificate builder (a traceback)."""
    import datetime as dt

    from cryptography.hazmat.primitives import hashes, serialization

    fleet, _ = keys.init_fleet(tmp_path, vessels=2)
    key = serialization.load_pem_private_key(fleet.ca_key.read_bytes(), password=None)
    old = x509.load_pem_x509_certificate(fleet.ca_cert.read_bytes())
    past = dt.datetime(2020, 1, 1, tzinfo=dt.UTC)
    expired = (x509.CertificateBuilder().subject_name(old.subject).issuer_name(old.subject)
               .public_key(key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(past).not_valid_after(past + dt.timedelta(days=30))
               .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
               .sign(key, hashes.SHA256()))
    fleet.ca_cert.write_bytes(expired.public_bytes(serialization.Encoding.PEM))
    with pytest.raises(UserError, match=r"expired on 2020-01-31.*--force"):
        keys.issue(tmp_path, "vessel", 0)


@settings(max_examples=100, deadline=None)
@given(host=st.text(max_size=40), endpoint=st.text(max_size=40))
def test_fuzz_issue_arguments_give_only_user_errors(fleet_dir, host, endpoint):
    root, _ = fleet_dir
    try:
        keys._san([host])
    except UserError:
        pass
    try:
        keys._check_tls_endpoint(endpoint)
    except UserError:
        pass
    assert keys.endpoint_host("tls/[::1]:7447") == "::1"


# ---------------------------------------------------------------------------------------
# Over real Zenoh with real certificates
# ---------------------------------------------------------------------------------------


def test_peer_without_a_certificate_cannot_connect(fleet_dir, bridge, tmp_path):
    root, endpoint = fleet_dir
    port = endpoint.rsplit(":", 1)[1]
    got: list[str] = []
    bridge.declare_subscriber("asvnav/**", lambda s: got.append(str(s.key_expr)))
    # plain TCP to the TLS port
    with pytest.raises(zenoh.ZError):
        zenoh.open(build_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"]))
    # TLS that trusts the fleet's CA but presents no certificate
    c = build_config(mode="client", connect=[endpoint])
    c.insert_json5("transport/link/tls/root_ca_certificate",
                   json.dumps(str(root / "ca" / "ca.pem")))
    with pytest.raises(zenoh.ZError):
        zenoh.open(c)
    # a certificate with the right name from another CA
    other = tmp_path / "other"
    keys.init_fleet(other, vessels=4)
    keys.issue(other, "vessel", 0, connect=[endpoint])
    with pytest.raises(zenoh.ZError):
        zenoh.open(build_config(other / "vessel-0" / "zenoh.json5"))
    # control: the fleet's own vessel-0 identity connects, and what it sends arrives
    with open_as(root, "vessel-0") as v0:
        v0.put("asvnav/r1/vessel/0/action", action_bytes("r1", 0, 1))
        wait_for(lambda: got == ["asvnav/r1/vessel/0/action"], what="vessel 0's action")


def test_vessel3_cannot_act_or_speak_for_vessel0(fleet_dir, bridge):
    root, _ = fleet_dir
    run = "acl-forge"
    actions: list[tuple[str, int]] = []
    alive: list[str] = []
    obs_at_0: list[bytes] = []
    bridge.declare_subscriber(P.any_vessel_key(run, "action"), lambda s: actions.append(
        (str(s.key_expr), P.decode_action(s.payload.to_bytes()).vessel)))
    bridge.liveliness().declare_subscriber(P.any_vessel_key(run, "alive"),
                                           lambda s: alive.append(str(s.key_expr)))
    with open_as(root, "vessel-3") as v3, open_as(root, "vessel-0") as v0:
        v0.declare_subscriber(P.obs_key(run, 0), lambda s: obs_at_0.append(
            s.payload.to_bytes()))
        spy: list[bytes] = []
        v3.declare_subscriber(P.obs_key(run, 0), lambda s: spy.append(s.payload.to_bytes()))
        tok_forged = v3.liveliness().declare_token(P.alive_key(run, 0))
        tok_own = v3.liveliness().declare_token(P.alive_key(run, 3))
        wait_for(lambda: P.alive_key(run, 3) in alive, what="vessel 3's own token")
        # the forged token was declared first, on the same link: it was dropped, not late
        assert P.alive_key(run, 0) not in alive
        # forged first, then genuine, on one link: the genuine one arriving means the
        # forged one was dropped, not merely late
        for step in range(1, 4):
            v3.put(P.action_key(run, 0), action_bytes(run, 0, step))
            v3.put(P.action_key(run, 0), action_bytes(run, 3, step))
        v3.put(P.obs_key(run, 0), b"forged observation")
        v3.put(P.action_key(run, 3), action_bytes(run, 3, 99))
        wait_for(lambda: (P.action_key(run, 3), 3) in actions, what="vessel 3's own action")
        assert all(key == P.action_key(run, 3) for key, _ in actions), actions
        # the bridge's observation for vessel 0 reaches vessel 0, never vessel 3
        bridge.put(P.obs_key(run, 0), b"real observation")
        wait_for(lambda: b"real observation" in obs_at_0, what="vessel 0's observation")
        # (vessel 3's own session hands its own put to its own subscriber, nothing more)
        assert obs_at_0 == [b"real observation"] and spy == [b"forged observation"]
        tok_forged.undeclare()
        tok_own.undeclare()

        # status: vessel 3 serves its own, but a reply in vessel 0's name is dropped
        def answer(query: zenoh.Query) -> None:
            query.reply(P.status_key(run, 0), P.encode_json({"vessel": 0, "forged": True}))
            query.reply(P.status_key(run, 3), P.encode_json({"vessel": 3}))

        q3 = v3.declare_queryable(P.status_key(run, 3), answer)
        q0 = v3.declare_queryable(P.status_key(run, 0), answer)  # denied at the bridge
        keys_seen: list[str] = []

        def status_replies() -> bool:
            keys_seen[:] = [str(r.ok.key_expr) for r in bridge.get(
                P.any_vessel_key(run, "status"), timeout=2.0) if r.ok is not None]
            return bool(keys_seen)
        wait_for(status_replies, what="vessel 3's status reply")
        assert keys_seen == [P.status_key(run, 3)]
        q3.undeclare()
        q0.undeclare()


def test_only_the_bridge_publishes_observations_and_episodes(fleet_dir, bridge):
    root, _ = fleet_dir
    run = "acl-episode"
    got: list[bytes] = []
    with open_as(root, "vessel-0") as v0, open_as(root, "vessel-3") as v3, \
            open_as(root, "operator-0") as op:
        v0.declare_subscriber(P.episode_key(run), lambda s: got.append(s.payload.to_bytes()))
        v0.declare_subscriber(P.obs_key(run, 0), lambda s: got.append(s.payload.to_bytes()))
        v0.declare_queryable(P.status_key(run, 0), lambda q: q.reply(
            P.status_key(run, 0), P.encode_json({"vessel": 0})))
        # wait until the subscriptions are routed: the bridge's messages arrive

        def routed() -> bool:
            bridge.put(P.episode_key(run), b"bridge episode 1")
            bridge.put(P.obs_key(run, 0), b"bridge observation 1")
            return b"bridge episode 1" in got and b"bridge observation 1" in got
        wait_for(routed, what="the bridge's episode message and observation")
        got.clear()
        marks: list[str] = []
        bridge.declare_subscriber(P.action_key(run, 3), lambda s: marks.append("v3"))
        for sender in (v3, op):
            sender.put(P.episode_key(run), b"forged episode")
            sender.put(P.obs_key(run, 0), b"forged observation")
            sender.delete(P.obs_key(run, 0))
        # markers behind the forged messages on the same links: once the bridge (the router)
        # has them, it has handled the forged ones; what it forwarded to vessel 0 then
        # arrives there before the bridge's next observation
        wait_for(lambda: (v3.put(P.action_key(run, 3), action_bytes(run, 3, 1)),
                          bool(marks))[1], what="vessel 3's marker")
        # the operator's marker: a status query that vessel 0 answers went the forged
        # messages' way (operator -> bridge -> vessel 0), behind them
        wait_for(lambda: any(r.ok is not None for r in op.get(P.status_key(run, 0),
                                                              timeout=5.0)),
                 what="vessel 0's answer to the operator")
        bridge.put(P.obs_key(run, 0), b"bridge observation 2")
        wait_for(lambda: b"bridge observation 2" in got, what="the bridge's observation")
        assert [g for g in got if not g.startswith(b"bridge")] == []


@pytest.fixture()
def vessel0_process(fleet_dir, tmp_path):
    """A real `asvnav vessel` (id 0, APF) with vessel 0's identity, run "acl-ctl"."""
    root, endpoint = fleet_dir
    fleet = VesselFleet(log_dir=tmp_path / "logs")
    fleet.start("vessel0", vessel_command(0, "acl-ctl", "apf", [endpoint], None,
                                          ["--zenoh-config",
                                           str(root / "vessel-0" / "zenoh.json5")]))
    yield fleet
    fleet.stop()


def test_only_an_operator_can_send_control(fleet_dir, bridge, vessel0_process):
    root, _ = fleet_dir
    run = "acl-ctl"
    seen: list[str] = []
    bridge.liveliness().declare_subscriber(P.alive_key(run, 0),
                                           lambda s: seen.append(str(s.key_expr)))
    wait_for(lambda: bool(seen), timeout=30, what=f"vessel 0's token:\n"
             f"{vessel0_process.log_tail('vessel0', 20)}")

    def replies(session: zenoh.Session, key: str, payload: bytes | None = None) -> list[dict]:
        out = []
        for r in session.get(key, payload=payload, timeout=5.0):
            if r.ok is not None:
                out.append(P.decode_json(r.ok.payload.to_bytes()))
        return out

    with open_as(root, "vessel-3") as v3, open_as(root, "vessel-0") as v0_twin, \
            open_as(root, "operator-0") as op:
        for session in (v3, v0_twin):  # another vessel, and vessel 0's own identity
            assert replies(session, P.control_key(run, 0, "reset")) == []
            assert replies(session, P.control_key(run, 0, "reload"),
                           P.encode_reload_request("/etc/shadow")) == []
            assert replies(session, P.status_key(run, 0)) == []
        ok = replies(op, P.control_key(run, 0, "reset"))
        assert ok and ok[0]["ok"] is True
        status = replies(op, P.status_key(run, 0))
        assert status and status[0]["vessel"] == 0 and status[0]["last_error"] is None


def test_secure_bridge_and_vessel_processes_log_and_replay_bit_for_bit(fleet_dir, tmp_path):
    """`asvnav sim run` with the bridge's config and one `asvnav vessel` per vessel with its
    own; the log records the settings in effect and replays exactly."""
    root, endpoint = fleet_dir
    run = f"sec-{os.getpid()}"
    out = tmp_path / "sec.mcap"
    spec = "paper:obstacles:0"  # 3 vessels
    with VesselFleet(log_dir=tmp_path / "logs") as fleet:
        fleet.start("bridge", [PY, "-m", "asvnav", "sim", "run", "--scenario", spec,
                               "--run", run, "--out", str(out), "--start-timeout", "60",
                               "--time-limit", "80", "--zenoh-config",
                               str(root / "bridge" / "zenoh.json5")])
        port = int(endpoint.rsplit(":", 1)[1])

        def listening() -> bool:
            with socket.socket() as s:
                return s.connect_ex(("127.0.0.1", port)) == 0
        wait_for(listening, timeout=30, what="the bridge's TLS port")
        for i in range(3):
            fleet.start(f"vessel{i}", [PY, "-m", "asvnav", "vessel", "--id", str(i),
                                       "--run", run, "--policy", "apf", "--zenoh-config",
                                       str(root / f"vessel-{i}" / "zenoh.json5")])
        try:
            rc = fleet.procs["bridge"].wait(120)
        except subprocess.TimeoutExpired:
            raise AssertionError(fleet.log_tail("bridge", 30)) from None
        assert rc == 0, fleet.log_tail("bridge", 30)
    log = read_run(out)
    assert not log.truncated and log.last_step > 0
    assert {s for a in log.actions.values() for s in a["source"]} == {"vessel"}
    from mcap.reader import make_reader

    with open(out, "rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    z = json.loads(meta["config"]["zenoh"])
    assert z["tls"] and z["mtls"] and z["access_control"] and z["multicast_scouting"] is False
    assert z["listen"] == [endpoint] and z["mode"] == "router"
    verify = subprocess.run([PY, "-m", "asvnav", "replay", str(out), "--verify"],
                            capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0 and "bit for bit" in verify.stdout, verify.stdout


def test_secure_demo_runs_and_replays_bit_for_bit(tmp_path):
    """The commands of docs/security.md's "Try it on one machine" (its block runs in the
    slow doc test only), with the fleet and the demo's files under tmp_path."""
    root = tmp_path / "fleet"
    assert main(["fleet", "keys", "init", str(root), "--vessels", "3"]) == 0
    assert main(["fleet", "keys", "issue", str(root), "--role", "bridge"]) == 0
    for i in range(3):
        assert main(["fleet", "keys", "issue", str(root), "--role", "vessel", "--id",
                     str(i)]) == 0
    png = tmp_path / "demo.png"
    demo = subprocess.run([PY, "-m", "asvnav", "demo", "--fleet", str(root), "--scenario",
                           "paper:obstacles:0", "--policy", "apf", "--out", str(png)],
                          capture_output=True, text=True, timeout=180)
    assert demo.returncode == 0, demo.stdout + demo.stderr
    assert "on tls/127.0.0.1:" in demo.stdout
    verify = subprocess.run([PY, "-m", "asvnav", "replay", str(png.with_suffix(".mcap")),
                             "--verify"], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0 and "bit for bit" in verify.stdout, verify.stdout
    # a fleet folder without a vessel's config is a one-line error
    demo = subprocess.run([PY, "-m", "asvnav", "demo", "--fleet", str(root), "--scenario",
                           "paper:obstacles:100", "--out", str(png)], capture_output=True,
                          text=True, timeout=60)
    assert demo.returncode == 2 and "no config for vessel-3" in demo.stderr


def test_a_vessel_host_needs_no_cryptography(tmp_path, fleet_dir):
    """A node given its files runs without `cryptography`; issuing without it is one line."""
    root, _ = fleet_dir
    code = (
        "import sys; sys.modules['cryptography'] = None\n"
        "from asvnav.cli import build_parser, main\n"
        "import asvnav.runtime.vessel, asvnav.sim_bridge.run\n"
        "from asvnav.zenoh_session import build_config, effective_settings\n"
        f"assert effective_settings(build_config({str(root / 'vessel-1' / 'zenoh.json5')!r}))"
        "['tls']\n"
        "build_parser(['--help'])\n"
        f"sys.exit(main(['fleet', 'keys', 'init', {str(tmp_path / 'f')!r}]))\n"
    )
    proc = subprocess.run([PY, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "asvnav: error: this command needs cryptography, which this install does not have: "
        "pip install 'asvnav[secure]'"]


def test_fleet_file_must_be_a_small_regular_file(tmp_path):
    (tmp_path / keys.FLEET_FILE).write_bytes(b" " * (keys.PEM_MAX_BYTES + 1))
    with pytest.raises(UserError, match="file too large"):
        keys.load_fleet(tmp_path)


def _fds_open_on(path: Path) -> list[str]:
    """This process's descriptors open on `path` (other threads' sockets don't count)."""
    found = []
    for fd in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):
            if os.readlink(f"/proc/self/fd/{fd}") == str(path):
                found.append(fd)
    return found


@pytest.mark.parametrize("make", ["fifo", "dir", "socket", "loop", "parent_file"])
def test_fleet_and_ca_files_of_the_wrong_kind_are_one_line_errors(tmp_path, make):
    """A FIFO, a directory, a socket or a link loop where the fleet file or the CA's files
    should be, or a file where a folder should be, is a UserError naming the file, and no
    descriptor is left open (a directory was a raw IsADirectoryError that leaked one)."""

    import shutil
    import tempfile

    # a short folder: a Unix socket's path is limited to 107 bytes, and --basetemp may be long
    root = Path(tempfile.mkdtemp(prefix="fk", dir="/tmp"))
    try:
        _wrong_kinds(root, make)
    finally:
        shutil.rmtree(root)


def _wrong_kinds(tmp_path: Path, make: str) -> None:
    fleet, _ = keys.init_fleet(tmp_path / "fleet", vessels=2)
    targets = [tmp_path / "fleet" / keys.FLEET_FILE, fleet.ca_cert, fleet.ca_key]
    for target in targets:
        saved = target.read_bytes()
        target.unlink()
        where = target
        if make == "fifo":
            os.mkfifo(target)
        elif make == "dir":
            target.mkdir()
        elif make == "socket":
            sock = socket.socket(socket.AF_UNIX)
            try:
                sock.bind(str(target))
            except BaseException:
                sock.close()
                raise
        elif make == "loop":
            target.symlink_to(target.name)
        else:
            target.write_bytes(saved)
            where = target / target.name
        for _ in range(3):
            with pytest.raises(UserError) as err:
                if target.name == keys.FLEET_FILE:
                    keys.load_fleet(where.parent)
                else:
                    keys._read_small(where, "CA file")
            assert str(where) in str(err.value) and "\n" not in str(err.value)
        assert _fds_open_on(target) == []
        if make == "socket":
            sock.close()
        if target.is_dir() and not target.is_symlink():
            target.rmdir()
        else:
            target.unlink()
        target.write_bytes(saved)
    assert keys.load_fleet(tmp_path / "fleet").vessels == 2


@pytest.mark.parametrize("value", ["true", "1.0", "\"1\"", "null"])
def test_fleet_file_format_must_be_the_integer_1(tmp_path, value):
    (tmp_path / keys.FLEET_FILE).write_text(f'{{"format": {value}, "vessels": 4}}')
    with pytest.raises(UserError, match="not an asvnav fleet file"):
        keys.load_fleet(tmp_path)
    (tmp_path / keys.FLEET_FILE).write_text('{"format": 1, "vessels": 4}')
    assert keys.load_fleet(tmp_path).vessels == 4
