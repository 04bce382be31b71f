"""argparse `type=` functions shared by the commands: checked numbers and output paths.

An error raised here is reported by argparse as `argument --x: <message>` with exit code 2,
before the command does any work. Standard library only.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path

from asvnav.errors import UserError
from asvnav.paths import check_output_dir, check_output_file


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def _float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1."""
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def non_negative_int(text: str) -> int:
    """An integer >= 0."""
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = _float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value:g}")
    return value


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    value = _float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value:g}")
    return value


def output_file(*suffixes: str) -> Callable[[str], Path]:
    """A writable output file ending with one of `suffixes` (see check_output_file)."""

    def parse(text: str) -> Path:
        try:
            return check_output_file(text, suffixes)
        except UserError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = "output file"
    return parse


def output_dir(text: str) -> Path:
    """A writable output directory, created if missing (see check_output_dir)."""
    try:
        return check_output_dir(text)
    except UserError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
