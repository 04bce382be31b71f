"""The `asvnav` command.

Each subpackage contributes its subcommands through a small `commands` module with a
`register(subparsers)` function. Those modules import only argparse-level things at the top,
so `asvnav --help` stays fast and never pulls in torch, matplotlib or zenoh.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import sys

from asvnav import __version__
from asvnav.errors import UserError

#: Modules that contribute subcommands, in the order they appear in `asvnav --help`.
COMMAND_MODULES: list[str] = [
    "asvnav.sim.commands",
    "asvnav.policies.commands",
    "asvnav.training.commands",
    "asvnav.export.commands",
    "asvnav.runtime.commands",
    "asvnav.sim_bridge.commands",
]


def build_parser() -> argparse.ArgumentParser:
    """Build the full argument parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="asvnav",
        description="Decentralized multi-vessel navigation with risk-aware distributional RL.",
    )
    parser.add_argument("--version", action="version", version=f"asvnav {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        if importlib.util.find_spec(name) is None:  # not written yet
            continue
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `asvnav` console script. Returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    func = getattr(args, "func", None)
    if func is None:
        # A group such as `asvnav sim` without its subcommand prints that group's help.
        (getattr(args, "_group_parser", None) or parser).print_help()
        return 2
    try:
        rc = func(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except UserError as exc:
        print(f"asvnav: error: {exc}", file=sys.stderr)
        return 2
    return int(rc or 0)


def add_group(sub: argparse._SubParsersAction, name: str, help: str) -> argparse._SubParsersAction:
    """Add a command group (like `asvnav sim`) and return its own subparsers object."""
    p = sub.add_parser(name, help=help, description=help)
    p.set_defaults(func=None, _group_parser=p)
    return p.add_subparsers(dest=f"{name}_command", metavar="SUBCOMMAND")


def require_matplotlib():
    """Import matplotlib with the Agg backend, or raise a UserError naming the extra."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise UserError(
            "this command draws, and needs matplotlib: pip install 'asvnav[viz]'"
        ) from exc
    return plt


if __name__ == "__main__":
    sys.exit(main())
