"""The metrics in blocks of ticks (``analysis/metrics.py``, "Memory"): every figure is the same,
bit for bit, whatever the block, including blocks that do not divide the tick count, and the
same as a straightforward computation over the whole run's arrays (the code of before, kept
here as the reference)."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest

from formation.analysis.metrics import (
    compute_metrics,
    connected_ticks,
    connectivity_metrics,
    error_series,
    estimator_errors,
    longest_runs,
    reconvergence,
    window_metrics,
)
from formation.contract.faults import first_tick
from formation.contract.radio import RANGE, UP
from formation.contract.scenario import Scenario, load_scenario
from formation.contract.trajectory import Trajectory
from formation.simulation.reference import run_reference

pytestmark = pytest.mark.fast

BLOCKS = (1, 7, 100, 333)  # 401 ticks: none divides it


@pytest.fixture(scope="module")
def partitioned() -> tuple[Scenario, Any]:
    """Followers 4 and 5 cut off during [1, 2) s, the run ended at 4 s: a heal, the links down
    by fault, and estimators that re-converge."""
    sc = load_scenario("faults-partition", ["run.T=4", "faults.1.t0=1.0", "faults.1.t1=2.0"])
    return sc, run_reference(sc)


def _json(x: Any) -> str:
    return json.dumps(x, sort_keys=True, default=repr)


def reference_reconvergence(traj: Trajectory, sc: Scenario) -> list[dict[str, Any]]:
    """``reconvergence`` as it was: the estimator's errors of the whole run in one array."""
    out = []
    dt = sc.run.dt
    err = estimator_errors(traj)
    last = err.shape[0] - 1
    for f in sc.faults:
        if f.kind != "partition" or not math.isfinite(f.t1):
            continue
        heal = first_tick(f.t1, dt)
        start = first_tick(f.t0, dt)
        during = err[start : heal + 1]
        before = err[max(0, start - round(1.0 / dt)) : start]
        per: dict[str, float | None] = {}
        for i in range(err.shape[1]):
            band = max(0.1, 2.0 * float(before[:, i].max())) if before.size else 0.1
            above = np.flatnonzero(err[heal:, i] >= band)
            if above.size == 0:
                per[str(i + 1)] = 0.0
            elif above[-1] == last - heal:
                per[str(i + 1)] = None
            else:
                per[str(i + 1)] = round(float((above[-1] + 1) * dt), 9)
        out.append(
            {
                "fault": f.index,
                "healed_at_s": heal * dt,
                "max_error_during": {
                    str(i + 1): round(float(during[:, i].max()), 6) for i in range(err.shape[1])
                },
                "band_before": {
                    str(i + 1): round(max(0.1, 2.0 * float(before[:, i].max())), 6)
                    for i in range(err.shape[1])
                },
                "reconverge_s": per,
            }
        )
    return out


def reference_connectivity(traj: Trajectory, n: int, dt: float) -> dict[str, Any]:
    """The connectivity figures from the whole run's arrays at once."""
    out = {}
    edges = np.asarray(traj.edges, dtype=np.int64).reshape(-1, 2)
    for view in ("range", "any"):
        down = traj.link_state == RANGE if view == "range" else traj.link_state != UP
        runs, starts = longest_runs(down)
        out[view] = (
            int(np.count_nonzero(~connected_ticks(~down, edges, n))),
            int(np.count_nonzero(down.any(axis=0))),
            runs.tolist(),
            starts.tolist(),
        )
    return out


def test_every_figure_is_the_same_whatever_the_block(partitioned: tuple[Scenario, Any]) -> None:
    sc, out = partitioned
    traj = out.trajectory
    assert traj.ticks == 400 and all(traj.ticks + 1 > b for b in BLOCKS)
    whole = _json(compute_metrics(traj, sc, out.events, block=10**9).as_dict())
    for block in BLOCKS:
        got = _json(compute_metrics(traj, sc, out.events, block=block).as_dict())
        assert got == whole, f"block = {block}"
    for block in (*BLOCKS, 10**9):
        assert _json(reconvergence(traj, sc, block)) == _json(reference_reconvergence(traj, sc))


def test_the_blocks_agree_with_the_whole_runs_arrays(partitioned: tuple[Scenario, Any]) -> None:
    sc, out = partitioned
    traj = out.trajectory
    assert reference_reconvergence(traj, sc)[0]["reconverge_s"]  # a heal to measure
    pos, vel, est = error_series(traj, sc)
    want = (float(pos.max()), float(vel.max()), float(est.max()))
    ref = reference_connectivity(traj, sc.n, sc.run.dt)
    assert ref["any"][1] > 0, "no link ever down: nothing tested"
    for block in BLOCKS:
        w = window_metrics(traj, sc, block=block)
        assert (w["max_pos_error"], w["max_vel_error"], w["max_estimator_error"]) == want
        got = connectivity_metrics(traj.link_state, traj.edges, sc.n, sc.run.dt, block=block)
        for view, (apart, ever, runs, _starts) in ref.items():
            assert got[view]["disconnected_ticks"] == apart
            assert got[view]["edges_ever_down"] == ever
            assert got[view]["longest_down_ticks"] == max(runs, default=0)


def test_a_block_below_one_tick_is_refused(partitioned: tuple[Scenario, Any]) -> None:
    sc, out = partitioned
    with pytest.raises(ValueError, match=r"block=0: must be >= 1 tick"):
        compute_metrics(out.trajectory, sc, out.events, block=0)
