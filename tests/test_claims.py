"""The paper's claims 1-6 (docs/model.md, "The paper's claims"), shown on the shipped scenarios.

Every long run is in-process (``orchestrator.simulate``, what ``formation simulate`` runs) on
the batch engine (``claim_run``): the scalar engine's bit-equal twin (tests/test_batch_engine.py,
over the full 60 s of paper-example-1, paper-example-2 and cp-stress), half the CPU at N = 5
(1.6 s against 3.1 s for paper-example-1), so every figure below is the reference's to the bit.
Claim 1 goes through the CLI exactly as ``formation simulate paper-example-1 --set
control.ca=false --set control.cp=false --json`` (the engine the CLI picks), and the longest run
(Example 2 at dt = 0.001) through ``formation simulate --engine batch``. The crafted pair of claim
5 (fast tier, which mutation testing runs) stays on the scalar engine. Runs are module-scoped
fixtures, shared between tests. Each assertion message carries the measured figure.
"""

from __future__ import annotations

import json
import math
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation.agent.law import ca_magnitude, w_ca
from formation.analysis.metrics import compute_metrics, tracking_errors
from formation.contract.geometry import distance_matrix
from formation.contract.scenario import Scenario, load_scenario, scenario_from_dict
from formation.contract.trajectory import Trajectory
from formation.leader.profiles import leader_input
from formation.orchestrator import RunResult, simulate

# --------------------------------------------------------------------------------------------
# Shared runs
# --------------------------------------------------------------------------------------------


def claim_run(name: str, overrides: tuple[str, ...] | list[str] = ()) -> RunResult:
    """``simulate(name, overrides)`` on the batch engine: the same bits as the scalar engine
    (tests/test_batch_engine.py), in half the CPU."""
    return simulate(name, overrides=list(overrides), engine="batch")


@pytest.fixture(scope="module")
def ex1() -> RunResult:
    return claim_run("paper-example-1")


@pytest.fixture(scope="module")
def ex1_half_dt() -> RunResult:
    return claim_run("paper-example-1", ["run.dt=0.005"])


@pytest.fixture(scope="module")
def ex1_hard() -> RunResult:
    return claim_run("paper-example-1", ["control.chattering_free=false"])


@pytest.fixture(scope="module")
def ex2() -> RunResult:
    return claim_run("paper-example-2")


FINE = ("paper-example-2", ["run.dt=0.001"])


@pytest.fixture(scope="module", autouse=True)
def ex2_fine_started(
    request: pytest.FixtureRequest,
    tmp_path_factory: pytest.TempPathFactory,
    formation_cmd: list[str],
) -> Iterator[tuple[subprocess.Popen[str], Path] | None]:
    """Example 2 at dt = 0.001 (60,000 ticks, the longest run) in a ``formation simulate``
    subprocess started when this module starts, so that it runs on the second core while the
    other claims run here; ``ex2_fine`` collects it (the test using it is the module's last).
    Not started when that test is not selected (``-k``, the mutation runs of docs/testing.md)."""
    if not any(item.name == "test_claim4_example2_fine_dt" for item in request.session.items):
        yield None
        return
    out = tmp_path_factory.mktemp("fine") / "ex2-dt0.001.npz"
    args = ["simulate", FINE[0], *[x for o in FINE[1] for x in ("--set", o)], "--json"]
    args += ["--engine", "batch"]  # the scalar one's bit-equal twin, 40 % less CPU at N = 5
    proc = subprocess.Popen(
        [*formation_cmd, *args, "--trajectory", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    yield proc, out
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


@pytest.fixture(scope="module")
def ex2_fine(
    ex2_fine_started: tuple[subprocess.Popen[str], Path] | None,
) -> tuple[RunResult, dict[str, Any]]:
    """The dt = 0.001 run as a RunResult (from its trajectory file) and its ``--json`` line."""
    assert ex2_fine_started is not None
    proc, out = ex2_fine_started
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr
    reported = json.loads(stdout.strip().splitlines()[-1])
    sc = load_scenario(*FINE)
    traj = Trajectory.load(out)
    res = RunResult(
        scenario=sc, metrics=compute_metrics(traj, sc), trajectory=traj, wall_s=reported["wall_s"]
    )
    return res, reported


@pytest.fixture(scope="module")
def cp_stress_on() -> RunResult:
    return claim_run("cp-stress")


@pytest.fixture(scope="module")
def cp_stress_off() -> RunResult:
    return claim_run("cp-stress", ["control.cp=false"])


def _summary(res: RunResult) -> str:
    return json.dumps(res.summary(), sort_keys=True)


# --------------------------------------------------------------------------------------------
# Claim 1: without CA and CP, followers 2 and 3 of Example 1 collide
# --------------------------------------------------------------------------------------------


@pytest.mark.processes
def test_claim1_example1_collides_without_ca_cp(formation: Any) -> None:
    proc = formation(
        "simulate",
        "paper-example-1",
        "--set",
        "control.ca=false",
        "--set",
        "control.cp=false",
        "--json",
    )
    assert proc.returncode == 0, proc.stderr
    m = json.loads(proc.stdout.strip().splitlines()[-1])
    assert m["min_pair"] == [2, 3], f"closest pair {m['min_pair']} at {m['min_pair_distance']:.4f}"
    assert m["min_pair_distance"] < 2.0, (
        f"min ||p_23|| = {m['min_pair_distance']:.4f}, not < 2r = 2"
    )
    assert m["collision_ticks"] > 0, f"collision_ticks = {m['collision_ticks']}"


# --------------------------------------------------------------------------------------------
# Claim 2: with CA and CP, no collision and no link at or beyond R_out
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_claim2_example1_no_collision_no_cut(ex1: RunResult) -> None:
    m = ex1.metrics
    assert m.min_pair_distance > 2.0, (
        f"min pair distance {m.min_pair_distance:.4f} <= 2r: {_summary(ex1)}"
    )
    assert m.collision_ticks == 0, f"collision_ticks = {m.collision_ticks}"
    assert m.out_of_range_edge_ticks == 0, f"out_of_range_edge_ticks = {m.out_of_range_edge_ticks}"
    # (max_link_length < R_out would follow from out_of_range_edge_ticks == 0: the link model
    # instead)
    assert ex1.trajectory.link_up.all(), "a link was down at some tick"


# --------------------------------------------------------------------------------------------
# Claim 3: Example 1 tracking errors go to zero, up to an O(dt) chattering band
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_claim3_example1_tracks(ex1: RunResult) -> None:
    m = ex1.metrics
    e_p, e_v = tracking_errors(ex1.trajectory, ex1.scenario)
    start_p, start_v = float(e_p[0].sum()), float(e_v[0].sum())
    assert m.final_pos_error < 1.5, (
        f"final sum ||e_p|| = {m.final_pos_error:.4f} (from {start_p:.2f})"
    )
    assert m.final_vel_error < 0.25, (
        f"final sum ||e_v|| = {m.final_vel_error:.4f} (from {start_v:.2f})"
    )
    # in the band over the whole last 10 s, not only at the last tick
    tail_p, tail_v = e_p.sum(axis=1)[-1000:].max(), e_v.sum(axis=1)[-1000:].max()
    assert tail_p < 1.5 and tail_v < 0.25, (
        f"last 10 s: sum ||e_p|| up to {tail_p:.4f}, ||e_v|| {tail_v:.4f}"
    )


@pytest.mark.slow
def test_claim3_residual_shrinks_with_dt(ex1: RunResult, ex1_half_dt: RunResult) -> None:
    coarse, fine = ex1.metrics, ex1_half_dt.metrics
    ratio_p = fine.final_pos_error / coarse.final_pos_error
    ratio_v = fine.final_vel_error / coarse.final_vel_error
    assert fine.ticks_done == 12000
    assert ratio_p < 0.75, (
        f"final pos error dt 0.005: {fine.final_pos_error:.4f}, "
        f"dt 0.01: {coarse.final_pos_error:.4f} "
        f"(ratio {ratio_p:.3f})"
    )
    assert ratio_v < 0.75, (
        f"final vel error dt 0.005: {fine.final_vel_error:.4f}, "
        f"dt 0.01: {coarse.final_vel_error:.4f} "
        f"(ratio {ratio_v:.3f})"
    )
    # the run at half the step is as safe as the other
    assert fine.collision_ticks == 0 and fine.out_of_range_edge_ticks == 0, _summary(ex1_half_dt)


# --------------------------------------------------------------------------------------------
# Claim 4: Example 2 velocity errors go to zero, position errors stay bounded
# --------------------------------------------------------------------------------------------


def paper_position_bound(sc: Scenario) -> dict[str, float]:
    """V1(0) of eq. (16) with the potentials of eqs. (7), (11), and 2 V1(0)/xi (Theorem 1).

    V1(0) = 1/2 sum_i ( sum_{j in N_i^ca} Psi_ca + sum_{j in N_i^conn} Psi_conn
                        + e_pi.e_pi + e_vi.e_vi ) + 1/2 E_p^T (L x I_m) E_p,
    with the true errors of eq. (3) at t = 0 and E_p^T (L x I) E_p = sum over edges of
    ||e_pi - e_pj||^2. The potentials are the integrals of the force magnitudes of docs/model.md
    from the band's outer edge, rho frozen at its t = 0 value (it is a parameter of phi):
    Psi_ca   = delta (1 - e^-rho) (1/(d - 2r + mu) - 1/(r_out - 2r + mu))        2r < d <= r_out
             = w_ca(d) delta (1 - e^-rho) (1/(d - 2r + mu) - 1/(r_bar - 2r + mu)) r_out < d <= r_bar
    Psi_conn = delta (1 - e^rho) (1/(R_out - d + mu) - 1/(R_out - R_in + mu))      R_in <= d < R_out
             = w_cp(d) delta (1 - e^rho) (1/(R_out - d + mu) - 1/(R_out - R_t + mu)) R_t <= d < R_in
    (each >= 0; the extracted eq. (11) is garbled and its literal sign negative, docs/model.md).
    xi is the least bound of Assumption 2, sup_t ||u0(t)||, sampled over one period of u0.
    """
    law = sc.law
    p = np.array([f.p for f in sc.followers])
    v = np.array([f.v for f in sc.followers])
    p0, v0 = np.array(sc.leader.p), np.array(sc.leader.v)
    tau = [f.tau.at(0.0) for f in sc.followers]
    e_p = p - p0 - np.array([x[0] for x in tau])
    e_v = v - v0 - np.array([x[1] for x in tau])
    psi_ca = psi_conn = 0.0
    for i in range(sc.n):
        nbrs = sc.topology.neighbours(i + 1)
        for j in range(sc.n):
            if i == j:
                continue
            d = float(np.linalg.norm(p[j] - p[i]))
            rho = float((v[i] - v[j]) @ (p[j] - p[i]) / d)
            if rho > 0 and 2 * law.r < d <= law.r_bar:
                g = law.delta_ca * (1 - math.exp(-rho))
                if d <= law.r_out:
                    psi_ca += g * (
                        1 / (d - 2 * law.r + law.mu) - 1 / (law.r_out - 2 * law.r + law.mu)
                    )
                else:
                    psi_ca += (
                        float(w_ca(d, law))
                        * g
                        * (1 / (d - 2 * law.r + law.mu) - 1 / (law.r_bar - 2 * law.r + law.mu))
                    )
            if (j + 1) in nbrs and rho < 0 and law.R_t <= d < law.R_out:
                g = law.delta_conn * (1 - math.exp(rho))
                outer = law.R_in if d >= law.R_in else law.R_t
                weight = (
                    1.0
                    if d >= law.R_in
                    else float(
                        1
                        + math.cos(
                            math.pi * (d - 2 * law.R_in + law.R_t) / (2 * (law.R_t - law.R_in))
                        )
                    )
                )
                psi_conn += (
                    weight * g * (1 / (law.R_out - d + law.mu) - 1 / (law.R_out - outer + law.mu))
                )
    laplacian = sum(float(np.sum((e_p[a - 1] - e_p[b - 1]) ** 2)) for a, b in sc.topology.edges)
    quadratic = float(np.sum(e_p * e_p) + np.sum(e_v * e_v))
    v1 = 0.5 * (psi_ca + psi_conn + quadratic) + 0.5 * laplacian
    ts = np.linspace(0.0, 2 * math.pi, 8001)
    xi = max(float(np.linalg.norm(leader_input(sc.leader.input, t, p0, v0))) for t in ts)
    return {
        "V1_0": v1,
        "psi_ca": psi_ca,
        "psi_conn": psi_conn,
        "quadratic": quadratic,
        "laplacian": laplacian,
        "xi": xi,
        "bound": 2 * v1 / xi,
        "bound_k3": 2 * v1 / sc.law.k3,
    }


@pytest.mark.fast
def test_claim4_paper_bound_computed() -> None:
    """V1(0) for Example 2, checked against its parts written out by hand from docs/model.md
    (p0 = v0 = 0, so e_p = p - tau_p(0), e_v = v - tau_v(0))."""
    b = paper_position_bound(load_scenario("paper-example-2"))
    s3 = math.sqrt(3.0)
    # sup ||u0|| of u0 = [0, 0.2 sin t + 0.02, 0.5 sin t + 0.1] is at sin t = 1:
    # sqrt(0.22^2 + 0.6^2)
    assert b["xi"] == pytest.approx(math.hypot(0.22, 0.6), rel=1e-9), b
    # e_p = [7, 0.4, 1], [1, -4, 4], [3 + 4 s3, 0, 1], [6 - 4 s3, 2, 2], [0.6, 0, 4];
    # e_v = [0.1, 0, 0], [0, -0.6, 0], [s3/2, 0.7, 0], [0.5 - s3/2, 0.5, 0], [0, 0.6, 0]
    e_p = [(7, 0.4, 1), (1, -4, 4), (3 + 4 * s3, 0, 1), (6 - 4 * s3, 2, 2), (0.6, 0, 4)]
    e_v = [(0.1, 0, 0), (0, -0.6, 0), (s3 / 2, 0.7, 0), (0.5 - s3 / 2, 0.5, 0), (0, 0.6, 0)]
    quadratic = sum(x * x for e in e_p + e_v for x in e)
    assert quadratic == pytest.approx(210.30475521, rel=1e-9)
    assert b["quadratic"] == pytest.approx(quadratic, rel=1e-12), b
    edges = [(1, 2), (1, 3), (2, 3), (2, 4), (3, 5), (4, 5)]
    laplacian = sum(
        (x - y) ** 2 for i, j in edges for x, y in zip(e_p[i - 1], e_p[j - 1], strict=False)
    )
    assert b["laplacian"] == pytest.approx(laplacian, rel=1e-12), b
    # the only CA pair at t = 0 is 1-4: d = sqrt(1 + 2.4^2 + 5^2) = 5.636 in the band, closing at
    # rho = (v1 - v4).(p4 - p1)/d = 0.4/d; counted once from each end. No CP pair (all d < R_t).
    d = math.sqrt(1 + 2.4**2 + 25)
    rho = 0.4 / d
    w = 1 + math.cos(math.pi * (d - 10 + 6) / 2)
    psi = w * 200 * (1 - math.exp(-rho)) * (1 / (d - 2 + 0.1) - 1 / (6 - 2 + 0.1))
    assert b["psi_ca"] == pytest.approx(2 * psi, rel=1e-12) and b["psi_conn"] == 0.0, b
    v1 = 0.5 * (2 * psi + quadratic) + 0.5 * laplacian
    assert b["V1_0"] == pytest.approx(v1, rel=1e-12), b
    assert b["bound"] == pytest.approx(2 * v1 / math.hypot(0.22, 0.6), rel=1e-9), b
    assert b["bound_k3"] == pytest.approx(2 * v1 / 5.0, rel=1e-12), b
    assert 842.0 < b["bound"] < 842.5 and 107.5 < b["bound_k3"] < 107.8, b


@pytest.mark.slow
def test_claim4_example2(ex2: RunResult) -> None:
    check_claim4(ex2)


def check_claim4(res: RunResult) -> None:
    m = res.metrics
    dt = res.scenario.run.dt
    vel_limit = 1.0 if dt >= 0.01 else 0.1
    assert m.collision_ticks == 0, f"dt {dt}: collision_ticks = {m.collision_ticks}"
    assert m.out_of_range_edge_ticks == 0, (
        f"dt {dt}: out_of_range_edge_ticks = {m.out_of_range_edge_ticks}"
    )
    assert m.final_vel_error < vel_limit, f"dt {dt}: final sum ||e_v|| = {m.final_vel_error:.4f}"
    e_p, e_v = tracking_errors(res.trajectory, res.scenario)
    sum_p = e_p.sum(axis=1)
    half = sum_p[sum_p.size // 2 :]
    assert half.max() < 10.0, (
        f"dt {dt}: sum ||e_p|| reached {half.max():.4f} over the second half (start {sum_p[0]:.2f})"
    )
    # Theorem 1: sum ||e_p(t)|| <= 2 V1(0)/xi at every t >= 0, for any xi with sup ||u0|| <= xi
    # < k3. Its premises hold here, and the tightest bound is the one at xi -> k3.
    bound = paper_position_bound(res.scenario)
    law = res.scenario.law
    assert law.k1 == -1.0 and law.k2 < 0 and law.k3 > bound["xi"] and law.eps2 > bound["xi"], bound
    worst = position_error_peak(res)
    assert worst["value"] <= bound["bound_k3"], (
        f"dt {dt}: sum ||e_p|| reached {worst['value']:.4f} at t = {worst['t']:g} s, above the "
        f"paper's bound 2 V1(0)/xi = {bound['bound_k3']:.2f} (xi -> k3)"
    )
    # velocity errors are small over the whole last sixth, not only at the end
    tail_v = e_v.sum(axis=1)[int(e_v.shape[0] * 5 / 6) :]
    assert tail_v.max() < 2 * vel_limit, (
        f"dt {dt}: sum ||e_v|| up to {tail_v.max():.4f} in the last 10 s"
    )


def position_error_peak(res: RunResult) -> dict[str, float]:
    """The largest sum_i ||e_pi|| over the whole run (ticks 0..K: the transient included), and
    when."""
    e_p, _ = tracking_errors(res.trajectory, res.scenario)
    sum_p = e_p.sum(axis=1)
    k = int(np.argmax(sum_p))
    return {"value": float(sum_p[k]), "t": float(res.trajectory.t[k])}


@pytest.mark.slow
def test_claim4_bound_holds_through_the_transient_and_fails_without_its_premises(
    ex2: RunResult,
) -> None:
    """The bound is checked at every tick: Example 2's peak, sum ||e_p|| = 29.85 at t = 0.03 s,
    is over a quarter of 2 V1(0)/k3 = 107.7 (the second half's < 10 does not imply it). Against
    a run outside Theorem 1's premises (eps1 = eps2 = 0.05 < sup ||u0|| = 0.64: the estimators
    cannot follow the leader) the same check fails, at about t = 22 s."""
    bound = paper_position_bound(ex2.scenario)["bound_k3"]
    peak = position_error_peak(ex2)
    assert 0.25 * bound < peak["value"] <= bound and peak["t"] < 1.0, (peak, bound)
    slow = claim_run("paper-example-2", ["control.eps1=0.05", "control.eps2=0.05", "run.T=30"])
    assert slow.scenario.law.eps2 < paper_position_bound(slow.scenario)["xi"]
    assert paper_position_bound(slow.scenario)["bound_k3"] == bound  # the same V1(0) and k3
    crossed = position_error_peak(slow)
    assert crossed["value"] > bound, (
        f"eps = 0.05: sum ||e_p|| only up to {crossed} (bound {bound:.2f})"
    )


# --------------------------------------------------------------------------------------------
# Claim 5: the chattering-free factor removes the jump of the force at r_out
# --------------------------------------------------------------------------------------------


def two_followers(chattering_free: bool) -> dict[str, Any]:
    """Follower 2 drifts towards follower 1 (its offset puts it at 4.5 < r_out): it crosses
    r_bar, then r_out, while closing; nobody else is around and the leader sits still."""
    return {
        "name": "two-followers",
        "dim": 2,
        "run": {"dt": 0.01, "T": 10.0},
        "control": {
            "k1": -1.0,
            "k2": -0.3,
            "k3": 0.0,
            "cp": False,
            "chattering_free": chattering_free,
        },
        "field": {
            "r": 1.0,
            "r_out": 5.0,
            "r_bar": 6.0,
            "R_t": 32.0,
            "R_in": 35.0,
            "R_out": 39.0,
            "delta_ca": 200.0,
            "delta_conn": 200.0,
            "mu": 0.1,
        },
        "topology": {"edges": [[1, 2]], "leader_links": [1]},
        "leader": {"p": [0.0, 0.0], "v": [0.0, 0.0]},
        "followers": [
            {"p": [0.0, 0.0], "tau": [0.0, 0.0]},
            {"p": [6.5, 0.0], "v": [-0.5, 0.0], "tau": [4.5, 0.0]},
        ],
    }


def _jumps(res: RunResult) -> np.ndarray:
    """max over followers of ||u[k+1] - u[k]||, per k."""
    return np.linalg.norm(np.diff(res.trajectory.u, axis=0), axis=-1).max(axis=1)


def _entries(res: RunResult, a: int, b: int) -> np.ndarray:
    """Ticks k with d_ab(k) > r_out >= d_ab(k+1) (0-based followers a, b)."""
    d = distance_matrix(res.trajectory.p)[:, a, b]
    r_out = res.scenario.law.r_out
    return np.flatnonzero((d[:-1] > r_out) & (d[1:] <= r_out))


@pytest.fixture(scope="module")
def two_runs() -> dict[bool, RunResult]:
    return {
        cf: simulate(scenario_from_dict(two_followers(cf), source="<two>")) for cf in (True, False)
    }


@pytest.mark.fast
def test_claim5_crafted_pair(two_runs: dict[bool, RunResult]) -> None:
    smooth, hard = two_runs[True], two_runs[False]
    jumps_smooth, jumps_hard = _jumps(smooth), _jumps(hard)
    entry_smooth, entry_hard = _entries(smooth, 0, 1), _entries(hard, 0, 1)
    assert entry_smooth.size and entry_hard.size, "the pair must cross r_out in both runs"
    for res, k in ((smooth, entry_smooth[0]), (hard, entry_hard[0])):
        tr = res.trajectory
        rel_p, rel_v = tr.p[k + 1, 1] - tr.p[k + 1, 0], tr.v[k + 1, 1] - tr.v[k + 1, 0]
        rho = -(rel_v @ rel_p) / np.linalg.norm(rel_p)
        assert rho > 0, f"the pair must be closing when it crosses r_out (rho = {rho})"
    k_hard = int(np.argmax(jumps_hard))
    assert jumps_hard.max() > 5.0, f"hard cut-off: largest control jump only {jumps_hard.max():.4f}"
    assert k_hard == entry_hard[0], (
        f"hard cut-off: the largest jump ({jumps_hard.max():.4f}) is at tick {k_hard}, "
        f"not at the r_out crossing (tick {entry_hard[0]})"
    )
    assert jumps_smooth.max() < 1.0, (
        f"chattering-free: largest control jump {jumps_smooth.max():.4f} "
        f"(at tick {int(np.argmax(jumps_smooth))}; r_out crossed at {entry_smooth[0]})"
    )
    assert jumps_hard.max() > 10 * jumps_smooth.max(), (jumps_hard.max(), jumps_smooth.max())
    # the reported metric says the same
    assert hard.metrics.max_control_jump > 10 * smooth.metrics.max_control_jump


@pytest.mark.slow
def test_claim5_example1_jump_at_r_out(ex1: RunResult, ex1_hard: RunResult) -> None:
    """On Example 1, followers 1 and 2 enter each other's r_out closing fast: the control jump
    of that tick is several times larger with the hard cut-off than with w_ca."""
    out = {}
    for name, res in (("w_ca", ex1), ("hard", ex1_hard)):
        entries = _entries(res, 0, 1)
        assert entries.size, f"{name}: followers 1 and 2 never cross r_out"
        k = int(entries[0])
        u = res.trajectory.u
        out[name] = max(float(np.linalg.norm(u[k + 1, q] - u[k, q])) for q in (0, 1))
    assert out["hard"] > 2 * out["w_ca"], (
        f"jump at the r_out entry of pair 1-2: hard cut-off {out['hard']:.3f}, "
        f"w_ca {out['w_ca']:.3f}"
    )


@pytest.mark.fast
def test_claim5_ca_magnitude_continuity_across_r_out() -> None:
    law = load_scenario("paper-example-1").law
    hard = load_scenario("paper-example-1", ["control.chattering_free=false"]).law
    h = 1e-9
    lo, hi = law.r_out - h, law.r_out + h
    smooth_gap = ca_magnitude(hi, 1.0, law) - ca_magnitude(lo, 1.0, law)
    hard_gap = ca_magnitude(hi, 1.0, hard) - ca_magnitude(lo, 1.0, hard)
    assert abs(smooth_gap) < 1e-6, f"chattering-free: |f_ca| jumps by {smooth_gap} across r_out"
    assert abs(hard_gap) > 10.0, f"hard cut-off: |f_ca| jumps only by {hard_gap} across r_out"


# --------------------------------------------------------------------------------------------
# Claim 6: connectivity preservation keeps links inside R_out (cp-stress)
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_claim6_cp_stress(cp_stress_on: RunResult, cp_stress_off: RunResult) -> None:
    off, on = cp_stress_off.metrics, cp_stress_on.metrics
    R_in = cp_stress_on.scenario.law.R_in
    assert off.out_of_range_edge_ticks > 0, (
        f"without CP no link is cut (max link {off.max_link_length:.3f})"
    )
    # the radio cut them: the link model's range-down edge-ticks are the metric's edge-ticks
    range_down = off.link_down_edge_ticks["range"]
    assert range_down == off.out_of_range_edge_ticks, (range_down, off.out_of_range_edge_ticks)
    assert on.out_of_range_edge_ticks == 0, (
        f"with CP out_of_range_edge_ticks = {on.out_of_range_edge_ticks}"
    )
    assert on.collision_ticks == 0, f"with CP collision_ticks = {on.collision_ticks}"
    # CP was needed: the longest link went into its full-strength band [R_in, R_out)
    assert on.max_link_length >= R_in, f"with CP max link {on.max_link_length:.4f}"
    assert cp_stress_on.trajectory.link_up.all()
    assert on.final_pos_error < 1.5, f"with CP final pos error {on.final_pos_error:.4f}"
    # Without CP the cuts are early and short: the links come back in range once the transient
    # is over, and the formation still converges (the distributed runs of both, over the cuts:
    # tests/test_faults.py).
    assert cp_stress_off.trajectory.link_up[-1].all(), (
        "without CP some link is still cut at the end"
    )
    assert off.final_pos_error < 1.5, (
        f"without CP the formation did not recover: final position error {off.final_pos_error:.3f}"
    )
    assert off.max_link_length > 39.0 > on.max_link_length, (
        off.max_link_length,
        on.max_link_length,
    )


@pytest.mark.slow
def test_claim6_example1_links_stay_short_without_cp() -> None:
    """docs/model.md: with the default topology Example 1 does not stretch 1-2, 1-3 past R_out even
    without CP (the paper's Fig. says otherwise; its topology is unknown)."""
    res = claim_run("paper-example-1", ["control.cp=false"])
    assert res.metrics.out_of_range_edge_ticks == 0, _summary(res)
    assert 20.0 < res.metrics.max_link_length < 30.0, f"max link {res.metrics.max_link_length:.3f}"


# --------------------------------------------------------------------------------------------
# Claim 4 at dt = 0.001: last, so the subprocess had the whole module's time to run
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
# its setup waits for the 60,000-tick run started with the module (ex2_fine allows it 600 s)
@pytest.mark.timeout(600)
def test_claim4_example2_fine_dt(ex2_fine: tuple[RunResult, dict[str, Any]]) -> None:
    res, reported = ex2_fine
    assert res.metrics.ticks_done == 60000
    # the CLI's figures are the metrics of the trajectory it wrote
    for key, value in res.metrics.as_dict().items():
        assert reported[key] == value, (
            f"{key}: --json says {reported[key]}, the trajectory gives {value}"
        )
    check_claim4(res)
