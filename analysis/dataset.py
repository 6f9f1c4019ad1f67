"""A run as an ``xarray.Dataset`` (the ``xarray`` extra): ``RunResult.to_dataset()``.

Dimensions: ``t`` (the K+1 state ticks, in seconds), ``t_u`` (the K control ticks), ``follower``
(ids 1..N), ``axis`` ("x", "y"[, "z"]), ``edge`` ("1-2", ...: the graph's links, 1-based).

| variable | dims | |
|---|---|---|
| ``p``, ``v``, ``p0hat``, ``v0hat`` | (t, follower, axis) | position, velocity, leader estimates |
| ``u`` | (t_u, follower, axis) | the control applied over each tick |
| ``p0``, ``v0`` | (t, axis) | the leader |
| ``link_state`` | (t, edge) | 0 up, 1 out of range, 2 cut by a fault, 3 endpoint lost |
| ``link_up`` | (t, edge) | the link carried data |
| ``active`` | (t, follower) | False while a follower is lost |

``attrs``: the result row's scalars (numbers and strings; booleans as 0/1, null left out) and the
whole row as JSON under ``row``, so a ``to_netcdf`` file keeps them.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

from formation.contract.errors import UserError
from formation.contract.scenario import Scenario
from formation.contract.trajectory import Trajectory

AXES = ("x", "y", "z")


def trajectory_dataset(traj: Trajectory, scenario: Scenario, row: Mapping[str, Any]) -> Any:
    try:
        import xarray as xr
    except ImportError:
        raise UserError(
            "to_dataset needs xarray: pip install 'formation-swarm[xarray]' (or pip install xarray)"
        ) from None
    dim = traj.p.shape[2]
    coords = {
        "t": traj.t,
        "t_u": traj.t[:-1],
        "follower": list(range(1, traj.p.shape[1] + 1)),
        "axis": list(AXES[:dim]),
        "edge": [f"{a}-{b}" for a, b in traj.edges.tolist()],
    }
    state = ("t", "follower", "axis")
    data: dict[str, tuple[tuple[str, ...], Any]] = {
        name: (state, getattr(traj, name)) for name in ("p", "v", "p0hat", "v0hat")
    }
    data["u"] = (("t_u", "follower", "axis"), traj.u)
    data["p0"] = (("t", "axis"), traj.p0)
    data["v0"] = (("t", "axis"), traj.v0)
    data["link_state"] = (("t", "edge"), traj.link_state)
    data["link_up"] = (("t", "edge"), traj.link_up)
    data["active"] = (("t", "follower"), traj.active)
    attrs: dict[str, Any] = {}
    for key, value in row.items():
        if isinstance(value, bool):
            attrs[key] = int(value)
        elif isinstance(value, (int, float, str)):
            attrs[key] = value
    attrs["row"] = json.dumps(dict(row), sort_keys=True, allow_nan=False)
    ds = xr.Dataset(data, coords=coords, attrs=attrs)
    ds["t"].attrs["units"] = "s"
    ds["t_u"].attrs["units"] = "s"
    ds["link_state"].attrs["meaning"] = "0 up, 1 out of range, 2 cut by a fault, 3 endpoint lost"
    ds.attrs["scenario_name"] = scenario.name
    return ds
