"""Paired comparisons shared by `asvnav experiment` and `asvnav safety`: the exact sign
(McNemar) test, and episode-by-episode pairs of two methods over seeds."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any


def sign_test_p(b: int, c: int) -> float:
    """Two-sided exact McNemar (sign) test p-value for b vs c discordant pairs."""
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(b, c) + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def paired_over_seeds(left: Mapping[int, Sequence[dict[str, Any]]],
                      right: Mapping[int, Sequence[dict[str, Any]]]
                      ) -> dict[str, dict[str, Any]]:
    """Per level, over every seed's pairs of the same scenario (seed s of `left` with seed
    s of `right`, episode lists in the same scenario order): {"pairs", "both",
    "only_left", "only_right", "neither", "p"}, p the two-sided sign-test p of the
    discordant pairs. Raises ValueError if the seeds or the scenarios do not match."""
    if set(left) != set(right):
        raise ValueError(f"paired runs need the same seeds, got {sorted(left)} and "
                         f"{sorted(right)}")
    out: dict[str, dict[str, Any]] = {}
    for seed, eps in left.items():
        other = right[seed]
        if len(eps) != len(other):
            raise ValueError(f"seed {seed}: {len(eps)} episodes paired with {len(other)}")
        for a, b in zip(eps, other, strict=True):
            if a.get("scenario") != b.get("scenario"):
                raise ValueError(f"seed {seed}: scenario {a.get('scenario')!r} paired with "
                                 f"{b.get('scenario')!r}")
            row = out.setdefault(str(a["level"]), {"pairs": 0, "both": 0, "only_left": 0,
                                                   "only_right": 0, "neither": 0})
            row["pairs"] += 1
            x, y = bool(a["success"]), bool(b["success"])
            row["both" if x and y else "only_left" if x else "only_right" if y
                else "neither"] += 1
    for row in out.values():
        row["p"] = sign_test_p(row["only_left"], row["only_right"])
    return dict(sorted(out.items()))
