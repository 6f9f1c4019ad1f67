"""Integrators of the double integrator p' = v, v' = u (eqs. 1-2), control held over a period.

``euler`` is the default and the reference (docs/model.md):
    p[k+1] = p[k] + dt v[k],   v[k+1] = v[k] + dt u[k]
``exact`` is the exact zero-order-hold solution of the double integrator:
    p[k+1] = p[k] + dt v[k] + (dt^2 / 2) u[k],   v[k+1] = v[k] + dt u[k]
Both work on any shape, one body ``(m,)`` or a stack ``(N, m)`` (the world's numpy arrays).

:func:`float_integrator` gives the same step on plain lists of floats, element by element, in
the same order of operations: the bits of the numpy step (a follower integrates its own
position for its neighbours with it, and loads no numpy: docs/architecture.md). This module
imports no numpy itself.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

    Array = NDArray[np.float64]

Integrator = Callable[["Array", "Array", "Array", float], tuple["Array", "Array"]]

Floats = Sequence[float]
FloatIntegrator = Callable[[Floats, Floats, Floats, float], tuple[list[float], list[float]]]


def euler(p: Array, v: Array, u: Array, dt: float) -> tuple[Array, Array]:
    """Forward Euler with zero-order hold: (p + dt v, v + dt u)."""
    return p + dt * v, v + dt * u


def exact_zoh(p: Array, v: Array, u: Array, dt: float) -> tuple[Array, Array]:
    """Exact solution under zero-order hold: (p + dt v + dt^2/2 u, v + dt u)."""
    return p + dt * v + (0.5 * dt * dt) * u, v + dt * u


def euler_floats(p: Floats, v: Floats, u: Floats, dt: float) -> tuple[list[float], list[float]]:
    """:func:`euler` on lists of floats, element by element."""
    return [p[c] + dt * v[c] for c in range(len(p))], [v[c] + dt * u[c] for c in range(len(v))]


def exact_zoh_floats(p: Floats, v: Floats, u: Floats, dt: float) -> tuple[list[float], list[float]]:
    """:func:`exact_zoh` on lists of floats, element by element (the same order of operations)."""
    h = 0.5 * dt * dt
    return (
        [p[c] + dt * v[c] + h * u[c] for c in range(len(p))],
        [v[c] + dt * u[c] for c in range(len(v))],
    )


INTEGRATORS: dict[str, Integrator] = {"euler": euler, "exact": exact_zoh}
FLOAT_INTEGRATORS: dict[str, FloatIntegrator] = {"euler": euler_floats, "exact": exact_zoh_floats}


def integrator(name: str) -> Integrator:
    """The integrator of that name (``run.integrator`` in a scenario)."""
    return INTEGRATORS[name]


def float_integrator(name: str) -> FloatIntegrator:
    """The same integrator on lists of floats (bit for bit the numpy one's results)."""
    return FLOAT_INTEGRATORS[name]
