"""Theorem 1's sufficient conditions, checked on a scenario (docs/model.md, "Theorem 1").

The theorem (formation tracking with the estimator of eq. 4) asks k1 = -1, k2 < 0,
k3 > xi = sup ||u0|| and, for the estimator, eps2 > xi. With an autonomous leader (u0 = 0, the
paper's Example 1) the sign term is not needed and k3 = 0 is allowed (Remark 2). A scenario
outside these conditions still runs: testing outside the theorem is a legitimate experiment; the
commands say so in one line and the result row carries ``theorem1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from formation.contract.scenario import Scenario
from formation.contract.scenario.types import (
    PiecewiseInput,
    SinusoidInput,
    WaypointInput,
    ZeroInput,
)


def _norm(x: tuple[float, ...] | list[float]) -> float:
    return math.sqrt(sum(c * c for c in x))


def sup_u0(spec: Any) -> float:
    """xi = sup over t >= 0 of ||u0(t)||, from the leader's input profile.

    * zero: 0;
    * sinusoid const + amp sin(omega t + phase): max(||const + amp||, ||const - amp||) (||.|| is
      convex in sin, so its largest value is at sin = +1 or -1); with several terms, the bound
      ||const|| + sum_k ||amp_k|| (reached when the terms can peak together);
    * piecewise: the largest ||u_k|| (0 before the first segment);
    * waypoints: u_max (the input is saturated at it).
    """
    if isinstance(spec, ZeroInput):
        return 0.0
    if isinstance(spec, SinusoidInput):
        if not spec.terms:
            return _norm(spec.const)
        if len(spec.terms) == 1:
            amp = spec.terms[0].amp
            plus = [c + a for c, a in zip(spec.const, amp, strict=True)]
            minus = [c - a for c, a in zip(spec.const, amp, strict=True)]
            return max(_norm(plus), _norm(minus))
        return _norm(spec.const) + sum(_norm(t.amp) for t in spec.terms)
    if isinstance(spec, PiecewiseInput):
        return max([_norm(v) for v in spec.values] + [0.0])
    if isinstance(spec, WaypointInput):
        return float(spec.u_max)
    raise TypeError(f"unknown leader input {type(spec).__name__}")


@dataclass(frozen=True)
class Theorem1:
    """Whether a scenario meets Theorem 1's sufficient conditions; ``why`` lists each one it
    breaks, with the numbers."""

    holds: bool
    why: str | None
    sup_u0: float

    def as_dict(self) -> dict[str, Any]:
        return {"holds": self.holds, "why": self.why, "sup_u0": round(self.sup_u0, 12)}

    def line(self, scenario_name: str) -> str | None:
        """The one line the commands print on stderr, or None when the conditions hold."""
        if self.holds:
            return None
        return (
            f"scenario {scenario_name} lies outside Theorem 1's sufficient conditions: {self.why} "
            "(the run goes ahead; docs/model.md)"
        )


def check_theorem1(scenario: Scenario) -> Theorem1:
    """Theorem 1's conditions on ``scenario`` (``docs/model.md``)."""
    law = scenario.law
    xi = sup_u0(scenario.leader.input)
    broken = []
    if law.k1 != -1.0:
        broken.append(f"k1 = {law.k1:g}, not -1")
    if not law.k2 < 0.0:
        broken.append(f"k2 = {law.k2:g}, not < 0")
    if xi == 0.0:  # an autonomous leader: the sign term is not needed (Remark 2)
        if law.k3 < 0.0:
            broken.append(f"k3 = {law.k3:g} < 0")
        if not law.eps2 > 0.0:
            broken.append(f"eps2 = {law.eps2:g}, not > 0")
    else:
        if not law.k3 > xi:
            broken.append(f"k3 = {law.k3:g} is not > sup ||u0|| = {xi:.4f}")
        if not law.eps2 > xi:
            broken.append(
                f"eps2 = {law.eps2:g} is not > sup ||u0|| = {xi:.4f} (the estimator's condition)"
            )
    return Theorem1(holds=not broken, why="; ".join(broken) or None, sup_u0=xi)
