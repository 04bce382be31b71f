"""`asvnav fleet ...`: the fleet command group (argparse-level imports only)."""

from __future__ import annotations

import argparse

from asvnav.cli import add_group


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `fleet` command group."""
    from asvnav.fleet.keys import add_keys_commands

    g = add_group(sub, "fleet", "operate a fleet: keys and secure Zenoh configs")
    add_keys_commands(g)
