"""The virtual leader's node logic, free of I/O: its state, one tick at a time."""

from __future__ import annotations

import numpy as np

from formation.contract.integrator import integrator
from formation.contract.scenario import Scenario
from formation.leader.profiles import leader_step


class LeaderCore:
    """The leader at tick ``tick``: (p0, v0); ``advance`` applies u0(t) over one period."""

    def __init__(self, scenario: Scenario) -> None:
        self.spec = scenario.leader.input
        self.dt = scenario.run.dt
        self.integrate = integrator(scenario.run.integrator)
        self.tick = 0
        self.p0 = np.array(scenario.leader.p, dtype=np.float64)
        self.v0 = np.array(scenario.leader.v, dtype=np.float64)
        self.u0_prev: np.ndarray | None = None

    def advance(self) -> np.ndarray:
        """Step to tick+1 with u0(tick * dt); returns the u0 applied."""
        t = self.tick * self.dt
        self.p0, self.v0, u0 = leader_step(self.spec, t, self.p0, self.v0, self.dt, self.integrate)
        self.u0_prev = u0
        self.tick += 1
        return u0
