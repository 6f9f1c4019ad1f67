"""What every check of ``formation replay --verify`` shares: the checks' names, in the order
their failures are reported; the tally of what each looked at and where each first failed; and
the two comparisons they make (to the bit, and the largest difference)."""

from __future__ import annotations

from typing import Any

import numpy as np

# The checks of --verify (docs/logs.md), in the order their failures are reported: the first
# failure is the earliest-tick failure of the first check in this order that failed.
CHECKS = (
    "pairing",
    "coverage",
    "sequence",
    "ends",
    "recording",
    "states",
    "law",
    "controls",
    "integration",
    "inboxes",
    "reports",
    "links",
    "leader",
)


class Tally:
    """How many items each check looked at, how many failed, and each check's earliest failure."""

    def __init__(self) -> None:
        self.checked = dict.fromkeys(CHECKS, 0)
        self.failed = dict.fromkeys(CHECKS, 0)
        self.first: dict[str, tuple[int, str]] = {}

    def ok(self, check: str, n: int = 1) -> None:
        self.checked[check] += n

    def fail(self, check: str, tick: int, what: str) -> None:
        self.checked[check] += 1
        self.failed[check] += 1
        if check not in self.first or tick < self.first[check][0]:
            self.first[check] = (tick, what)

    def first_failure(self) -> tuple[str | None, str | None]:
        for check in CHECKS:
            if check in self.first:
                return check, self.first[check][1]
        return None, None


def largest_diff(a: Any, b: Any) -> float:
    """The largest |a - b| (inf if either is not finite, or the shapes differ)."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.shape != y.shape:
        return float("inf")
    if x.size == 0:
        return 0.0
    d = float(np.max(np.abs(x - y)))
    return d if np.isfinite(d) else float("inf")


def bits_differ(a: Any, b: Any) -> bool:
    """Not the same float64 values, to the bit (-0.0 and 0.0 differ; a shape change differs)."""
    x = np.ascontiguousarray(a, dtype="<f8")
    y = np.ascontiguousarray(b, dtype="<f8")
    return x.shape != y.shape or x.tobytes() != y.tobytes()
