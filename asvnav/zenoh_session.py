"""Zenoh configuration from command-line options, shared by `asvnav vessel` and the bridge.

The configuration is built in layers: a JSON5 file (``--zenoh-config FILE``, Zenoh's own
format, else the file named by ``ZENOH_CONFIG``), then the command-line overrides
``--zenoh-mode``, ``--connect``, ``--listen`` and
``--[no-]multicast-scouting`` on top, then asvnav's safe defaults for what neither set:

- listen on loopback only (``tcp/127.0.0.1:0`` for a peer, ``tcp/127.0.0.1:7447`` for a
  router; ``tls/...`` when the file restricts the links to TLS), never on every interface
  as Zenoh's own default does; a multi-host run says ``--listen`` explicitly;
- no UDP multicast scouting unless ``--multicast-scouting`` or the file asks for it.

Relative certificate and key paths under ``transport/link/tls`` in a file are taken
relative to the file's folder (Zenoh itself would take them relative to the working
directory), so that a folder written by ``asvnav fleet keys issue`` can be copied anywhere.
`effective_settings` reads back what is in force (for the run's log). Importing this module
does not import zenoh.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import stat
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from asvnav.errors import UserError, printable
from asvnav.paths import FileMissing, FileRefused, read_regular_file

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

MODES = ("peer", "client", "router")
#: Default of --connect-timeout (s): how long a client keeps trying to reach its router.
#: Long enough to start the vessels first and the bridge (the router) minutes later.
DEFAULT_CONNECT_TIMEOUT = 300.0
#: Loopback listen endpoints used when neither the file nor --listen names any.
LOOPBACK_LISTEN = {"peer": "127.0.0.1:0", "router": "127.0.0.1:7447"}
#: The path-valued TLS settings (Zenoh 1.x, under transport/link/tls).
TLS_PATH_KEYS = ("root_ca_certificate", "listen_private_key", "listen_certificate",
                 "connect_private_key", "connect_certificate")


def add_zenoh_args(parser: argparse.ArgumentParser, modes: Sequence[str] = MODES,
                   mode_option: str = "--zenoh-mode", legacy_mode: bool = False) -> None:
    """Add the Zenoh connection options to `parser` (in their own argument group).

    The session mode is ``--zenoh-mode`` on every command (the bridge's ``--mode`` is its
    stepping mode) and goes to ``args.zenoh_mode``; `legacy_mode` also accepts the old
    ``--mode`` of `asvnav vessel`, hidden from the help.
    """
    group = parser.add_argument_group(
        "zenoh", "How to reach the Zenoh network: the file first, then these overrides, then "
        "the safe defaults (listen on loopback only, no multicast scouting).")
    group.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="Zenoh configuration file (JSON5, Zenoh's own format), e.g. one written by "
        "`asvnav fleet keys issue` (TLS certificates and access control); default: the file "
        "named by $ZENOH_CONFIG, if set",
    )
    group.add_argument(
        mode_option,
        dest="zenoh_mode",
        choices=list(modes),
        help="Zenoh session mode (default: the file's, else peer)"
        + ("; router makes this process the rendezvous point of the other hosts"
           if "router" in modes else ""),
    )
    if legacy_mode:  # the old name, kept working but not shown
        group.add_argument("--mode", dest="zenoh_mode", choices=list(modes),
                           help=argparse.SUPPRESS)
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)",
    )
    group.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/192.168.1.10:7447 (repeatable; default: "
        "the file's, else loopback only)",
    )
    scout = group.add_mutually_exclusive_group()
    scout.add_argument(
        "--multicast-scouting",
        dest="multicast_scouting",
        action="store_const",
        const=True,
        default=None,
        help="discover other nodes by UDP multicast (default: the file's, else off)",
    )
    scout.add_argument(
        "--no-multicast-scouting",
        dest="multicast_scouting",
        action="store_const",
        const=False,
        help="no UDP multicast discovery, even if the file turns it on",
    )
    add_connect_timeout_arg(group)


def add_connect_timeout_arg(group: argparse._ActionsContainer) -> None:
    """Add --connect-timeout (used by `asvnav vessel`, `sim run` and `fleet`)."""
    group.add_argument(
        "--connect-timeout",
        type=float,
        default=DEFAULT_CONNECT_TIMEOUT,
        metavar="S",
        help="client mode: keep trying to reach the router for up to S seconds, so that "
        "the router may start later (default %(default)g; 0: one try)",
    )


def _check_endpoint(endpoint: str) -> str:
    proto, sep, address = endpoint.partition("/")
    if not sep or not proto or not address or any(c.isspace() for c in endpoint):
        raise UserError(
            f"invalid Zenoh endpoint {endpoint!r}: expected PROTOCOL/ADDRESS, "
            "e.g. tcp/127.0.0.1:7447"
        )
    return endpoint


#: Largest Zenoh config file read (a config is a few kB; this refuses a mistaken big file).
CONFIG_MAX_BYTES = 1 << 20


def _get(config: zenoh.Config, key: str) -> Any:
    """The value of `key` in `config` as a Python object (None if unset or unknown)."""
    import zenoh

    try:
        return json.loads(config.get_json(key))
    except (zenoh.ZError, ValueError):
        return None


def _insert(config: zenoh.Config, key: str, value: object) -> None:
    import zenoh

    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise UserError(f"invalid Zenoh setting {key}={printable(repr(value), 200)}: "
                        f"{zenoh_message(exc)}") from None


def _load_file(path: str) -> zenoh.Config:
    """The JSON5 config file at `path`, read once through one checked descriptor (a FIFO
    swapped in after a check cannot block the read; a YAML file, which Zenoh reads only
    by path, is checked the same way first); relative TLS paths made absolute."""
    import zenoh

    try:
        data = read_regular_file(path, CONFIG_MAX_BYTES)
    except FileMissing:
        raise UserError(f"Zenoh config file not found: {path}") from None
    except FileRefused as exc:
        raise UserError(f"Zenoh config file {path} refused: {exc}") from None
    try:
        text = data.decode("utf-8")
        if path.lower().endswith((".yaml", ".yml")):  # Zenoh reads YAML only from a file
            config = zenoh.Config.from_file(path)
        else:
            config = zenoh.Config.from_json5(text)
    except UnicodeDecodeError:
        raise UserError(f"invalid Zenoh config file {path}: not UTF-8 text") from None
    except zenoh.ZError as exc:
        raise UserError(f"invalid Zenoh config file {path}: {zenoh_message(exc)}") from None
    base = os.path.dirname(os.path.abspath(path))
    for name in TLS_PATH_KEYS:  # relative certificate paths: relative to the file
        key = f"transport/link/tls/{name}"
        value = _get(config, key)
        if isinstance(value, str) and value and not os.path.isabs(value):
            value = os.path.join(base, value)
            _insert(config, key, value)
        if isinstance(value, str) and value:  # Zenoh opens these itself: no FIFO, no device
            try:
                st = os.stat(value)
            except (OSError, ValueError):
                continue  # Zenoh names a missing file when the session opens
            if not stat.S_ISREG(st.st_mode) or st.st_size > CONFIG_MAX_BYTES:
                raise UserError(f"Zenoh config file {path}: {name} "
                                f"{printable(value, 200)} is not a regular file of at most "
                                f"{CONFIG_MAX_BYTES} bytes")
    return config


def build_config(
    config_file: str | os.PathLike[str] | None = None,
    mode: str | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    multicast_scouting: bool | None = None,
) -> zenoh.Config:
    """Build a zenoh.Config: `config_file` (JSON5) if given, the overrides, the safe defaults.

    `connect`/`listen` replace the file's endpoint lists when non-empty;
    `multicast_scouting` (None: the file's, else off) switches UDP multicast discovery.
    Listen endpoints that neither the file nor `listen` set become loopback only
    (`LOOPBACK_LISTEN`). Raises UserError for a missing or invalid file or a bad override.
    """
    import zenoh

    config = _load_file(os.fspath(config_file)) if config_file is not None else zenoh.Config()
    overrides: list[tuple[str, object]] = []
    if mode is not None:
        if mode not in MODES:
            raise UserError(f"invalid Zenoh mode {mode!r}; choose one of {', '.join(MODES)}")
        overrides.append(("mode", mode))
    if connect:
        overrides.append(("connect/endpoints", [_check_endpoint(e) for e in connect]))
    if listen:
        overrides.append(("listen/endpoints", [_check_endpoint(e) for e in listen]))
    if multicast_scouting is not None:
        overrides.append(("scouting/multicast/enabled", bool(multicast_scouting)))
    for key, value in overrides:
        _insert(config, key, value)
    # Safe defaults, for what neither the file nor the command line said.
    if _get(config, "scouting/multicast/enabled") is None:
        _insert(config, "scouting/multicast/enabled", False)
    if _get(config, "listen/endpoints") == _get(zenoh.Config(), "listen/endpoints"):
        effective_mode = _get(config, "mode") or "peer"
        protocols = _get(config, "transport/link/protocols")
        proto = "tls" if isinstance(protocols, list) and "tcp" not in protocols else "tcp"
        address = LOOPBACK_LISTEN.get(effective_mode)
        _insert(config, "listen/endpoints", [f"{proto}/{address}"] if address else [])
    log.debug("zenoh config overrides: %s", overrides)
    return config


def effective_settings(config: zenoh.Config) -> dict[str, Any]:
    """What `config` puts in force, for the record: mode, endpoints, scouting, TLS, ACL."""
    tls = _get(config, "transport/link/tls") or {}
    acl = _get(config, "access_control") or {}
    listen = _get(config, "listen/endpoints")
    connect = _get(config, "connect/endpoints")
    mode = _get(config, "mode") or "peer"
    if isinstance(listen, dict):  # Zenoh's mode-dependent form
        listen = listen.get(mode, [])
    if isinstance(connect, dict):
        connect = connect.get(mode, [])
    return {
        "mode": mode,
        "listen": listen,
        "connect": connect,
        "multicast_scouting": bool(_get(config, "scouting/multicast/enabled")),
        "protocols": _get(config, "transport/link/protocols"),
        "tls": bool(tls.get("root_ca_certificate")),
        "mtls": bool(tls.get("enable_mtls")),
        "access_control": bool(acl.get("enabled")),
        "access_control_default": acl.get("default_permission") if acl.get("enabled") else None,
    }


def zenoh_message(exc: BaseException) -> str:
    """A zenoh error's text without the Rust source locations (" at /path/file.rs:123."),
    on one line, escaped and cut: its parser quotes the config it was given."""
    text = re.sub(r"\s*at \S+\.rs:\d+\.?", "", str(exc))
    return printable(re.sub(r"\s+", " ", text).strip(), 500) or type(exc).__name__


def _is_client(config: zenoh.Config) -> bool:
    try:
        return json.loads(config.get_json("mode")) == "client"
    except (ValueError, TypeError, AttributeError):  # unreadable: treat as not a client
        return False


class SessionStopped(Exception):
    """`open_session`'s `stop` was set before a session opened (a signal, a shutdown)."""


def open_session(config: zenoh.Config, connect_timeout: float | None = None,
                 stop: threading.Event | None = None) -> zenoh.Session:
    """zenoh.open(config), with a failure (cannot listen, cannot connect, ...) raised as a
    UserError whose one line says what went wrong.

    In client mode a session that cannot reach a router yet is tried again, with a log
    line, until `connect_timeout` seconds have passed (None: DEFAULT_CONNECT_TIMEOUT; 0:
    one try), so that vessels may start before their router. Other failures (a bad
    endpoint, an address already in use) are raised at once. Once `stop` is set, no
    further try is made: SessionStopped is raised.
    """
    import zenoh

    timeout = DEFAULT_CONNECT_TIMEOUT if connect_timeout is None else float(connect_timeout)
    if not timeout >= 0:
        raise UserError(f"--connect-timeout must be >= 0 seconds, got {connect_timeout!r}")
    client = _is_client(config)
    t0 = time.monotonic()
    wait, tries, next_note = 0.2, 0, 0.0
    while True:
        if stop is not None and stop.is_set():
            raise SessionStopped()
        tries += 1
        try:
            session = zenoh.open(config)
        except zenoh.ZError as exc:
            message = zenoh_message(exc)
            retry = client and ("Unable to connect" in message or "timeout" in message)
            left = timeout - (time.monotonic() - t0)
            if not retry or left <= 0:
                waited = (f" (gave up after {time.monotonic() - t0:.0f} s and {tries} tries; "
                          "see --connect-timeout)") if retry and tries > 1 else ""
                raise UserError(f"cannot open the Zenoh session: {message}{waited}") from None
            now = time.monotonic() - t0
            if now >= next_note:
                log.warning("cannot reach the Zenoh router yet (%s); trying again for up to "
                            "%.0f s more (--connect-timeout)", message, left)
                next_note = now + 10.0
            # a retry back-off, not a synchronisation; cut short by a stop, which is polled:
            # a signal handler sets it in this thread, and Event.wait holds the event's
            # lock for a few bytecodes, so a set() landing there would deadlock
            end = time.monotonic() + min(wait, left)
            while not (stop is not None and stop.is_set()):
                rest = end - time.monotonic()
                if rest <= 0:
                    break
                time.sleep(min(rest, 0.05))
            wait = min(2.0, wait * 1.5)
            continue
        if tries > 1:
            log.warning("reached the Zenoh router after %.1f s (%d tries)",
                        time.monotonic() - t0, tries)
        return session


def config_file_from_args(args: argparse.Namespace) -> str | None:
    """--zenoh-config, else the ZENOH_CONFIG environment variable (as Zenoh's own tools and
    `zenoh.Config.from_env` read it), else None."""
    return getattr(args, "zenoh_config", None) or os.environ.get("ZENOH_CONFIG") or None


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """Build the zenoh.Config described by the options `add_zenoh_args` added."""
    return build_config(
        config_file=config_file_from_args(args),
        mode=getattr(args, "zenoh_mode", None),
        connect=getattr(args, "connect", None) or (),
        listen=getattr(args, "listen", None) or (),
        multicast_scouting=getattr(args, "multicast_scouting", None),
    )
