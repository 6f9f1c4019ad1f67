"""The virtual leader: its input profiles u0(t) and its own forward-Euler step (eq. 1).

u0 is unknown to the followers (Assumption 2); only the leader process evaluates it.
"""

from __future__ import annotations

import bisect
import math

import numpy as np
from numpy.typing import NDArray

from formation.contract.integrator import Integrator
from formation.contract.scenario import (
    LeaderInput,
    PiecewiseInput,
    SinusoidInput,
    WaypointInput,
    ZeroInput,
)

Array = NDArray[np.float64]


def leader_input(spec: LeaderInput, t: float, p0: Array, v0: Array) -> Array:
    """u0 at time t for the leader at (p0, v0); shape (m,)."""
    if isinstance(spec, ZeroInput):
        return np.zeros_like(p0)
    if isinstance(spec, SinusoidInput):
        u = np.array(spec.const, dtype=np.float64)
        for term in spec.terms:
            u = u + np.array(term.amp, dtype=np.float64) * math.sin(term.omega * t + term.phase)
        return u
    if isinstance(spec, PiecewiseInput):
        k = bisect.bisect_right(spec.times, t) - 1
        if k < 0:
            return np.zeros_like(p0)
        return np.array(spec.values[k], dtype=np.float64)
    if isinstance(spec, WaypointInput):
        p_ref, v_ref = waypoint_reference(spec, t)
        u = spec.kp * (p_ref - p0) + spec.kd * (v_ref - v0)
        norm = math.sqrt(float(np.dot(u, u)))
        if norm > spec.u_max:
            u = u * (spec.u_max / norm)
        return u
    raise TypeError(f"unknown leader input {spec!r}")


def waypoint_reference(spec: WaypointInput, t: float) -> tuple[Array, Array]:
    """Position and velocity at t of the piecewise-linear path through the timed waypoints."""
    points = np.array(spec.points, dtype=np.float64)
    times = spec.times
    if t <= times[0]:
        return points[0].copy(), np.zeros(points.shape[1])
    if t >= times[-1]:
        return points[-1].copy(), np.zeros(points.shape[1])
    k = bisect.bisect_right(times, t) - 1
    span = times[k + 1] - times[k]
    vel = (points[k + 1] - points[k]) / span
    return points[k] + (t - times[k]) * vel, vel


def leader_step(
    spec: LeaderInput, t: float, p0: Array, v0: Array, dt: float, integrate: Integrator
) -> tuple[Array, Array, Array]:
    """One tick of the leader: (p0(k+1), v0(k+1), u0(k))."""
    u0 = leader_input(spec, t, p0, v0)
    p_next, v_next = integrate(p0, v0, u0, dt)
    return p_next, v_next, u0
