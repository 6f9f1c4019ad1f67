"""Integrators of the double integrator p' = v, v' = u (eqs. 1-2), control held over a period.

``euler`` is the default and the reference (docs/model.md):
    p[k+1] = p[k] + dt v[k],   v[k+1] = v[k] + dt u[k]
``exact`` is the exact zero-order-hold solution of the double integrator:
    p[k+1] = p[k] + dt v[k] + (dt^2 / 2) u[k],   v[k+1] = v[k] + dt u[k]
Both work on any shape, one body ``(m,)`` or a stack ``(N, m)``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
Integrator = Callable[[Array, Array, Array, float], tuple[Array, Array]]


def euler(p: Array, v: Array, u: Array, dt: float) -> tuple[Array, Array]:
    """Forward Euler with zero-order hold: (p + dt v, v + dt u)."""
    return p + dt * v, v + dt * u


def exact_zoh(p: Array, v: Array, u: Array, dt: float) -> tuple[Array, Array]:
    """Exact solution under zero-order hold: (p + dt v + dt^2/2 u, v + dt u)."""
    return p + dt * v + (0.5 * dt * dt) * u, v + dt * u


INTEGRATORS: dict[str, Integrator] = {"euler": euler, "exact": exact_zoh}


def integrator(name: str) -> Integrator:
    """The integrator of that name (``run.integrator`` in a scenario)."""
    return INTEGRATORS[name]
