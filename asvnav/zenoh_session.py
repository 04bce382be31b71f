"""Zenoh configuration from command-line options, shared by `asvnav vessel` and the bridge.

The configuration is built in layers: a JSON5 file (``--zenoh-config FILE``, Zenoh's own
format), then the command-line overrides ``--mode``, ``--connect``, ``--listen`` and
``--no-multicast-scouting`` on top. Importing this module does not import zenoh.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
from collections.abc import Sequence
from typing import TYPE_CHECKING

from asvnav.errors import UserError

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

MODES = ("peer", "client", "router")


def add_zenoh_args(parser: argparse.ArgumentParser, modes: Sequence[str] = MODES) -> None:
    """Add the Zenoh connection options to `parser` (in their own argument group)."""
    group = parser.add_argument_group(
        "zenoh", "How to reach the Zenoh network (the file first, then these overrides)."
    )
    group.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="Zenoh configuration file (JSON5, Zenoh's own format)",
    )
    group.add_argument(
        "--mode",
        choices=list(modes),
        help="Zenoh session mode (default: the file's, else peer)",
    )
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
        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)",
    )
    group.add_argument(
        "--no-multicast-scouting",
        action="store_true",
        help="disable UDP multicast discovery (use with --connect/--listen)",
    )


def _check_endpoint(endpoint: str) -> str:
    proto, sep, address = endpoint.partition("/")
    if not sep or not proto or not address or any(c.isspace() for c in endpoint):
        raise UserError(
            f"invalid Zenoh endpoint {endpoint!r}: expected PROTOCOL/ADDRESS, "
            "e.g. tcp/127.0.0.1:7447"
        )
    return endpoint


def build_config(
    config_file: str | os.PathLike[str] | None = None,
    mode: str | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    multicast_scouting: bool | None = None,
) -> zenoh.Config:
    """Build a zenoh.Config: `config_file` (JSON5) if given, then the overrides.

    `connect`/`listen` replace the file's endpoint lists when non-empty;
    `multicast_scouting` (None: leave as is) switches UDP multicast discovery.
    Raises UserError for a missing or invalid file or a bad override.
    """
    import zenoh

    if config_file is not None:
        path = os.fspath(config_file)
        if not os.path.isfile(path):
            raise UserError(f"Zenoh config file not found: {path}")
        try:
            config = zenoh.Config.from_file(path)
        except zenoh.ZError as exc:
            raise UserError(f"invalid Zenoh config file {path}: {zenoh_message(exc)}") from None
    else:
        config = zenoh.Config()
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
        try:
            config.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise UserError(
                f"invalid Zenoh setting {key}={value!r}: {zenoh_message(exc)}") from None
    log.debug("zenoh config overrides: %s", overrides)
    return config


def zenoh_message(exc: BaseException) -> str:
    """A zenoh error's text without the Rust source locations (" at /path/file.rs:123.")."""
    text = re.sub(r"\s*at \S+\.rs:\d+\.?", "", str(exc))
    return re.sub(r"\s+", " ", text).strip() or type(exc).__name__


def open_session(config: zenoh.Config) -> zenoh.Session:
    """zenoh.open(config), with a failure (cannot listen, cannot connect, ...) raised as a
    UserError whose one line says what went wrong."""
    import zenoh

    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise UserError(f"cannot open the Zenoh session: {zenoh_message(exc)}") from None


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """Build the zenoh.Config described by the options `add_zenoh_args` added."""
    return build_config(
        config_file=getattr(args, "zenoh_config", None),
        mode=getattr(args, "mode", None),
        connect=getattr(args, "connect", None) or (),
        listen=getattr(args, "listen", None) or (),
        multicast_scouting=False if getattr(args, "no_multicast_scouting", False) else None,
    )
