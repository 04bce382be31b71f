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
import os
import sys
from typing import NoReturn

from asvnav import BLAS_THREADS_DEFAULT, __version__, lifeline, paths
from asvnav.errors import MAX_ERROR_CHARS, UserError, error_text, printable

#: Set before numpy is first imported: the matrix products asvnav makes (the safety layer's
#: current predictor, a few hundred rows at most) are faster on one BLAS thread, and an
#: evaluation already runs one process per core, where OpenBLAS's spinning threads take the
#: cores the other workers need (measured: twice the CPU time for the same evaluation,
#: docs/safety.md). torch does not use it. A value set in the environment is kept.
os.environ.setdefault("OPENBLAS_NUM_THREADS", BLAS_THREADS_DEFAULT)

#: Top-level command -> the module that registers it, in the order of `asvnav --help`.
#: A module may register several commands; running one command imports only its module,
#: so that `asvnav vessel` never loads training or plotting code.
COMMANDS: dict[str, str] = {
    "demo": "asvnav.sim_bridge.commands",
    "sim": "asvnav.sim.commands",
    "evaluate": "asvnav.policies.commands",
    "vessel": "asvnav.runtime.commands",
    "replay": "asvnav.sim_bridge.commands",
    "fleet": "asvnav.fleet.commands",
    "train": "asvnav.training.commands",
    "sweep": "asvnav.training.sweep",
    "export": "asvnav.export.commands",
    "import-reference": "asvnav.export.commands",
    "model": "asvnav.export.commands",
    "experiment": "asvnav.experiments.commands",
    "safety": "asvnav.experiments.safety",
}
COMMAND_MODULES: list[str] = list(dict.fromkeys(COMMANDS.values()))
#: Command group -> modules that add subcommands to it with `extend_group(name, subparsers)`.
#: `sim run` is the bridge's: the simulator core (asvnav.sim) must not depend on the bridge.
GROUP_EXTENSIONS: dict[str, list[str]] = {"sim": ["asvnav.sim_bridge.commands"]}


class _Parser(argparse.ArgumentParser):
    """argparse's parser, whose usage errors are one printable line: argparse quotes the
    user's words as they are (`unrecognized arguments: ...`), and a word may hold a line
    break or a terminal escape. Its subcommands' parsers are of this class too."""

    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {printable(message, MAX_ERROR_CHARS)}\n")


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The argument parser. Given argv naming a command, only that command's module loads."""
    parser = _Parser(
        prog="asvnav",
        description="Decentralized multi-vessel navigation with risk-aware distributional RL.",
    )
    parser.add_argument("--version", action="version", version=f"asvnav {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    first = next((a for a in (argv or []) if not a.startswith("-")), None)
    modules = [COMMANDS[first]] if first in COMMANDS else COMMAND_MODULES
    for name in modules:
        if importlib.util.find_spec(name) is None:  # not written yet
            continue
        importlib.import_module(name).register(sub)
    for group, extenders in GROUP_EXTENSIONS.items():
        group_sub = getattr(sub.choices.get(group), "asvnav_subparsers", None)
        if group_sub is None:  # that group is not loaded for this command
            continue
        for name in extenders:
            if importlib.util.find_spec(name) is not None:
                importlib.import_module(name).extend_group(group, group_sub)
    _add_verbose_everywhere(sub, set())
    return parser


def _add_verbose_everywhere(sub: argparse._SubParsersAction, seen: set[int]) -> None:
    """Let every (sub)command accept -v/--verbose after its name too (`asvnav sim run -v`):
    counted apart from the top-level option (a subparser's defaults would reset it) and
    added to it in `main`."""
    for p in sub.choices.values():
        if id(p) in seen:
            continue
        seen.add(id(p))
        if not any("-v" in a.option_strings for a in p._actions):
            p.add_argument("-v", "--verbose", action="count", dest="verbose_sub",
                           default=argparse.SUPPRESS, help="more log output")
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                _add_verbose_everywhere(a, seen)


#: Optional dependencies (top-level module -> the pyproject extra that installs it).
OPTIONAL_MODULES = {
    "torch": "train",
    "onnx": "train",
    "matplotlib": "viz",
    "pettingzoo": "pettingzoo",
    "numba": "fast",
    "cryptography": "secure",
    "ray": "cluster",
}


def settle_interrupt() -> None:
    """Clear CPython's record of an unhandled KeyboardInterrupt once it has been handled.

    CPython (3.11 to 3.13 at least) notes "a KeyboardInterrupt left the program" whenever one
    leaves code run by `exec`/`eval` of a string, even when an outer `except` catches it;
    `dataclasses` and `namedtuple` build their methods that way, so a Ctrl-C that lands
    while a module defining them is imported sets the note. Under `python -m asvnav` the
    interpreter reads it after finalizing and kills itself with SIGINT (exit status -2)
    instead of exiting with the code `main` returned (130: "interrupted"). Every `exec` of a
    string clears the note before it runs, so an empty one clears it; a script entry point
    (the `asvnav` console script) never reads it.
    """
    exec("")  # noqa: S102 - a constant empty string: only its side effect on the note


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `asvnav` console script. Returns the process exit code."""
    if argv is None:
        argv = sys.argv[1:]
    try:  # started by a VesselFleet: end with it, even if it is killed
        lifeline.arm()
    except lifeline.ParentGone as exc:
        print(f"asvnav: error: {exc}", file=sys.stderr)
        return 1
    parser = build_parser(argv)
    paths.forget_created_dirs()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # a bad argument after an --out that made its directories
        if exc.code:
            paths.remove_created_dirs()
        raise
    args._argv = list(argv)  # the arguments as given, for a command that records them
    try:
        rc = _run(parser, args)
    except BaseException:
        paths.remove_created_dirs()
        raise
    if rc != 0:  # a failed command leaves no empty directory it made for its output
        paths.remove_created_dirs()
    return rc


def _run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    verbosity = args.verbose + getattr(args, "verbose_sub", 0)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(verbosity, 2),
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
    except ModuleNotFoundError as exc:  # an optional dependency this install does not have
        extra = OPTIONAL_MODULES.get((exc.name or "").partition(".")[0])
        if extra is None:
            raise
        print(
            f"asvnav: error: this command needs {exc.name}, which this install does not "
            f"have: pip install 'asvnav[{extra}]'",
            file=sys.stderr,
        )
        return 2
    except UserError as exc:  # escaped: a message may quote a hostile file or peer
        print(f"asvnav: error: {error_text(exc)}", file=sys.stderr)
        return int(exc.exit_code)
    except BrokenPipeError:  # the reader went away (`asvnav replay ... | head`): stop quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1
    except OSError as exc:  # a file system failure the command did not foresee: no traceback
        where = f" {printable(exc.filename, 1000)}:" if exc.filename else ""
        print(f"asvnav: error:{where} {printable(exc.strerror or exc, 500)}", file=sys.stderr)
        return 2
    return int(rc or 0)


def add_group(sub: argparse._SubParsersAction, name: str, help: str) -> argparse._SubParsersAction:
    """Add a command group (like `asvnav sim`) and return its own subparsers object."""
    p = sub.add_parser(name, help=help, description=help)
    p.set_defaults(func=None, _group_parser=p)
    group_sub = p.add_subparsers(dest=f"{name}_command", metavar="SUBCOMMAND")
    p.asvnav_subparsers = group_sub  # type: ignore[attr-defined]  # for GROUP_EXTENSIONS
    return group_sub


if __name__ == "__main__":
    sys.exit(main())
