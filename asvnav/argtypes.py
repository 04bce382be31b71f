"""argparse `type=` functions shared by the commands: checked numbers and output paths.

An error raised here is reported by argparse as `argument --x: <message>` with exit code 2,
before the command does any work. Standard library only.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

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


def _checked(convert: Callable[[str], Any], ok: Callable[[Any], bool],
             rule: str) -> Callable[[str], Any]:
    """An argparse type: convert(text), then refuse a value for which ok() is false."""

    def parse(text: str) -> Any:
        value = convert(text)
        if not ok(value):
            shown = f"{value:g}" if isinstance(value, float) else value
            raise argparse.ArgumentTypeError(f"{rule}, got {shown}")
        return value

    return parse


#: An integer >= 1.
positive_int = _checked(_int, lambda v: v >= 1, "must be at least 1")
#: An integer >= 0.
non_negative_int = _checked(_int, lambda v: v >= 0, "must be >= 0")
#: A finite number > 0.
positive_float = _checked(_float, lambda v: v > 0, "must be > 0")
#: A finite number >= 0.
non_negative_float = _checked(_float, lambda v: v >= 0, "must be >= 0")

def int_in(lo: int, hi: int) -> Callable[[str], Any]:
    """An argparse type: an integer in lo..hi."""
    return _checked(_int, lambda v: lo <= v <= hi, f"must be {lo:,} to {hi:,}")


#: The longest wait an option may ask for (s, about 11.6 days): Python's waits overflow
#: (OverflowError) past about 9e9 s, and nobody means a wait of centuries.
MAX_SECONDS = 1e6
#: A duration in seconds: finite, > 0 and at most MAX_SECONDS.
seconds = _checked(_float, lambda v: 0 < v <= MAX_SECONDS,
                   f"must be a number of seconds in (0, {MAX_SECONDS:g}]")
#: A playback speed: 0.01 (a 0.5 s step lasts 50 s) to 1000 times real time.
playback_speed = _checked(_float, lambda v: 0.01 <= v <= 1000, "must be in [0.01, 1000]")
#: A certificate's validity in days: 1 to 36500 (100 years; dates past 9999 overflow).
validity_days = _checked(_int, lambda v: 1 <= v <= 36500, "must be 1 to 36500 days")
#: A polling interval in seconds: 0.01 (a busy loop below) to 3600.
interval_seconds = _checked(_float, lambda v: 0.01 <= v <= 3600,
                            "must be a number of seconds in [0.01, 3600]")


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
