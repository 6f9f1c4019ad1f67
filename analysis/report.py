"""``formation report LOG [LOG2 ...]``: a run's metrics and the paper's figures, from its log or
from the ``.npz`` file of ``--trajectory`` (which carries its scenario and events).

The trajectory is rebuilt from the log's ``world/state`` messages (``analysis.logfile``), so
the metrics are computed by the very function the run uses (``compute_metrics``) on the very
numbers it had: they equal the run's. Figures (matplotlib's Agg backend; PNG, or SVG / PDF with
``--format``):

* ``trajectories.png``: paths with formation snapshots at a few times (the paper's Figs. 4, 7;
  3-D runs in a 3-D plot);
* ``distances.png``: every pair's distance with 2r, and every graph link's length with R_t and
  R_out (Figs. 5, 8);
* ``tracking.png``: position and velocity tracking errors ||e_p||, ||e_v|| (Figs. 6, 9);
* ``links.png``: each link's state over time (up, in the CP band, out of range, down by a link
  fault, an endpoint lost);
* ``control.png``: the control effort ||u_i|| of each follower.

Given several logs, each figure overlays (or sets side by side) them, e.g. a run without and
with CA and CP (Fig. 5(a) against 5(b)).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from formation.analysis.logfile import RunLog, load_trajectory, network_drops, open_log
from formation.analysis.metrics import compute_metrics, tracking_errors
from formation.contract.errors import UserError
from formation.contract.geometry import distance_matrix, edge_lengths
from formation.contract.scenario import Scenario, scenario_from_dict
from formation.contract.trajectory import Trajectory

FIGURES = ("trajectories", "distances", "tracking", "links", "control")
FORMATS = ("png", "svg", "pdf")  # --format: raster, or vector figures for papers
LOG_COLOURS = ("tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown")
SNAPSHOT_SHADES = (
    "0.75",
    "0.55",
    "0.35",
    "0.1",
)  # the formation's graph, early (light) to late (dark)
SNAPSHOT_STYLES = (":", "-.", "--", "-")
STATE_COLOURS = ("#2ca02c", "#ff9f1c", "#d62728", "#9467bd", "#7f7f7f")
STATE_LABELS = (
    "up (d < R_t)",
    "up, CP band (R_t <= d < R_out)",
    "down: out of range (d >= R_out)",
    "down: a link fault (cut, loss, burst, partition, delay)",
    "down: an endpoint lost",
)


@dataclass
class LoadedRun:
    """One input of ``formation report``: a run log (``log``), or a ``--trajectory`` file."""

    path: Path
    scenario: Scenario
    traj: Trajectory
    events: list[dict[str, Any]]
    metrics: dict[str, Any]
    label: str
    mode: str = "run"
    engine: str | None = "distributed"
    run_id: str | None = None
    log: RunLog | None = None


def load_run(path: str | Path) -> LoadedRun:
    """A run log (``run.mcap``, or its directory) or a ``.npz`` written by ``--trajectory``."""
    if str(path).endswith(".npz"):
        return load_trajectory_file(path)
    log = open_log(path)
    traj, events = load_trajectory(log)
    metrics = compute_metrics(traj, log.scenario, events).as_dict()
    # network links: the real network's drops, per path, apart from the link model's (emulated)
    metrics["network_drops"] = network_drops(log)
    return LoadedRun(
        log.path,
        log.scenario,
        traj,
        events,
        metrics,
        run_label(log.scenario),
        run_id=log.run_id,
        log=log,
    )


def load_trajectory_file(path: str | Path) -> LoadedRun:
    """A ``--trajectory`` file: its arrays and the scenario, events and mode it carries."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    meta = Trajectory.load_meta(path)
    if meta is None or not isinstance(meta.get("scenario"), dict):
        raise UserError(
            f"{path}: a trajectory file without its scenario (written by an older version); "
            "write it again with --trajectory, or report the run's log"
        )
    spec = meta["scenario"]
    try:
        scenario = scenario_from_dict(
            spec["raw"],
            source=str(spec.get("source", path)),
            applied=[str(o) for o in spec.get("overrides", [])],
        )
    except UserError as exc:
        raise UserError(f"{path}: its scenario does not validate: {exc}") from None
    except (KeyError, TypeError, AttributeError) as exc:
        raise UserError(
            f"{path}: its scenario is unreadable ({type(exc).__name__}: {exc})"
        ) from None
    traj = Trajectory.load(path)
    if traj.p.shape[1:] != (scenario.n, scenario.dim) or traj.edges.shape[0] != len(
        scenario.topology.edges
    ):
        raise UserError(
            f"{path}: its arrays do not fit its scenario ({traj.p.shape[1]} followers, "
            f"{traj.edges.shape[0]} links)"
        )
    events = [e for e in meta.get("events", []) if isinstance(e, dict)]
    metrics = compute_metrics(traj, scenario, events).as_dict()
    return LoadedRun(
        path,
        scenario,
        traj,
        events,
        metrics,
        run_label(scenario),
        mode=str(meta.get("mode", "simulate")),
        engine=meta.get("engine"),
        run_id=meta.get("run_id"),
    )


def run_label(sc: Scenario) -> str:
    """A run's name in the figures and the text: the scenario, its overrides, the switches, the
    seed and the number of faults (each fault in full in the trajectories' title and the text)."""
    law = sc.law
    flags = f"CA {'on' if law.ca else 'off'}, CP {'on' if law.cp else 'off'}, seed {sc.run.seed}"
    if sc.faults:
        flags += f", {len(sc.faults)} fault{'s' if len(sc.faults) > 1 else ''}"
    return " ".join([sc.name, *sc.overrides]) + f" ({flags})"


def _pyplot() -> Any:
    try:
        import matplotlib
    except ImportError:
        raise UserError(
            "formation report needs matplotlib for its figures: "
            "pip install 'formation-swarm[report]' (or pip install matplotlib)"
        ) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


@dataclass
class Report:
    """What ``formation report`` made: the runs it read and the figures it wrote."""

    runs: list[LoadedRun]
    out: Path
    figures: list[str]

    def values(self, run: LoadedRun) -> dict[str, Any]:
        """One run's part of its result row: its metrics, the log, and the report's figures."""
        out = {
            **run.metrics,
            "engine": run.engine,
            "run_id": run.run_id,
            "log": str(run.path),
            "label": run.label,
            "effort": effort(run),
            "report_dir": str(self.out),
            "figures": self.figures,
        }
        if run.log is not None:  # a run log: what the recorder counted
            rec = run.log.recording or {}
            out.update(
                {
                    "recording": str(run.log.path),
                    "recording_complete": bool(rec.get("complete")),
                    **{
                        k: rec.get(k)
                        for k in (
                            "messages_sent",
                            "messages_recorded",
                            "messages_lost",
                            "lost_by_key",
                            "unverified",
                        )
                    },
                }
            )
        return out


def report(paths: list[str], out_dir: str | Path | None = None, fmt: str = "png") -> Report:
    """Metrics of every log (or ``--trajectory`` file) and the figures, in ``fmt`` (png, svg,
    pdf); ``formation report``, its rows: ``Report.values``."""
    if not paths:
        raise UserError("formation report: give at least one log")
    if fmt not in FORMATS:
        raise UserError(f"--format {fmt}: expected one of {', '.join(FORMATS)}")
    runs = [load_run(p) for p in paths]
    plt = _pyplot()
    out = (
        Path(out_dir)
        if out_dir is not None
        else runs[0].path.parent / ("report" if len(runs) == 1 else "report-compare")
    )
    out.mkdir(parents=True, exist_ok=True)
    figures = []
    for name, fn in (
        ("trajectories", fig_trajectories),
        ("distances", fig_distances),
        ("tracking", fig_tracking),
        ("links", fig_links),
        ("control", fig_control),
    ):
        fig = fn(plt, runs)
        path = out / f"{name}.{fmt}"
        fig.savefig(path, dpi=110, format=fmt)
        plt.close(fig)
        figures.append(str(path))
    return Report(runs=runs, out=out, figures=figures)


def effort(run: LoadedRun) -> dict[str, float]:
    """Per follower, the integral of ||u_i||^2 dt over the run (a control effort figure)."""
    dt = run.scenario.run.dt
    sq = np.sum(run.traj.u * run.traj.u, axis=-1)
    return {str(i + 1): float(np.sum(sq[:, i]) * dt) for i in range(sq.shape[1])}


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------


def _follower_colours(plt: Any, n: int) -> list[Any]:
    cmap = plt.get_cmap("tab10" if n <= 10 else "viridis")
    return [cmap(i % 10) if n <= 10 else cmap(i / max(n - 1, 1)) for i in range(n)]


def _snapshot_ticks(traj: Trajectory, count: int = 4) -> list[int]:
    last = traj.p.shape[0] - 1
    return sorted({round(x) for x in np.linspace(0, last, count)})


def fig_trajectories(plt: Any, runs: list[LoadedRun]) -> Any:
    dim = runs[0].scenario.dim
    cols = len(runs)
    if dim == 3:
        fig = plt.figure(figsize=(6.5 * cols, 6.0))
        axes = [fig.add_subplot(1, cols, c + 1, projection="3d") for c in range(cols)]
    else:
        fig, axs = plt.subplots(1, cols, figsize=(6.5 * cols, 6.0), squeeze=False)
        axes = list(axs[0])
    for ax, run in zip(axes, runs, strict=True):
        tr, sc = run.traj, run.scenario
        n = sc.n
        colours = _follower_colours(plt, n)
        snaps = _snapshot_ticks(tr)
        edges = np.array(sc.topology.edges, dtype=int).reshape(-1, 2) - 1
        for i in range(n):
            pts = tr.p[:, i, :]
            ax.plot(
                *[pts[:, d] for d in range(dim)],
                color=colours[i],
                lw=1.2,
                label=f"follower {i + 1}",
            )
        ax.plot(*[tr.p0[:, d] for d in range(dim)], color="k", ls="--", lw=1.2, label="leader")
        # each snapshot's graph in its own shade and line style, named in the legend (labels next to
        # the formations overlapped where they pass close to each other)
        for s_i, k in enumerate(snaps):
            p = tr.p[k]
            shade = SNAPSHOT_SHADES[s_i % len(SNAPSHOT_SHADES)]
            style = SNAPSHOT_STYLES[s_i % len(SNAPSHOT_STYLES)]
            for e, (a, b) in enumerate(edges):
                ax.plot(
                    *[[p[a, d], p[b, d]] for d in range(dim)],
                    color=shade,
                    ls=style,
                    lw=0.9,
                    alpha=0.9,
                    label=f"formation at t = {tr.t[k]:g} s" if e == 0 else None,
                )
            for i in range(n):
                ax.scatter(
                    *[[p[i, d]] for d in range(dim)],
                    color=colours[i],
                    s=28,
                    edgecolor="k",
                    lw=0.4,
                    zorder=3,
                )
            ax.scatter(*[[tr.p0[k, d]] for d in range(dim)], marker="*", color="k", s=90, zorder=4)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        if dim == 3:
            ax.set_zlabel("z [m]")
        else:
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(True, alpha=0.3)
        faults = "".join(f"\n{f.describe()}" for f in sc.faults)
        ax.set_title(
            f"{run.label}{faults}\ntrajectories, formation at t = "
            + ", ".join(f"{tr.t[k]:g}" for k in snaps)
            + " s",
            fontsize=10 if not faults else 8,
        )
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig


def fig_distances(plt: Any, runs: list[LoadedRun]) -> Any:
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9.0, 7.5), sharex=True)
    single = len(runs) == 1
    law = runs[0].scenario.law
    for c, run in enumerate(runs):
        tr, sc = run.traj, run.scenario
        n = sc.n
        dist = distance_matrix(tr.p)
        iu, ju = np.triu_indices(n, k=1)
        pairs = dist[:, iu, ju]
        edges = np.array(sc.topology.edges, dtype=int).reshape(-1, 2) - 1
        links = dist[:, edges[:, 0], edges[:, 1]] if len(edges) else np.zeros((len(tr.t), 0))
        if single:
            colours = _follower_colours(plt, max(len(iu), 1))
            for q in range(pairs.shape[1]):
                top.plot(
                    tr.t,
                    pairs[:, q],
                    lw=0.9,
                    color=colours[q % len(colours)],
                    label=f"||p_{iu[q] + 1}{ju[q] + 1}||" if pairs.shape[1] <= 12 else None,
                )
            for e in range(links.shape[1]):
                a, b = edges[e]
                bottom.plot(
                    tr.t,
                    links[:, e],
                    lw=0.9,
                    label=f"link {a + 1}-{b + 1}" if links.shape[1] <= 12 else None,
                )
        else:
            colour = LOG_COLOURS[c % len(LOG_COLOURS)]
            top.plot(tr.t, pairs, lw=0.6, color=colour, alpha=0.3)
            top.plot(
                tr.t, pairs.min(axis=1), lw=2.0, color=colour, label=f"{run.label}: closest pair"
            )
            if links.shape[1]:
                bottom.plot(tr.t, links, lw=0.6, color=colour, alpha=0.3)
                bottom.plot(
                    tr.t,
                    links.max(axis=1),
                    lw=2.0,
                    color=colour,
                    label=f"{run.label}: longest link",
                )
    _closest_inset(top, runs, law, single)
    top.axhline(2 * law.r, color="red", ls="--", lw=1.2, label=f"2r = {2 * law.r:g} (collision)")
    top.axhline(
        law.r_out, color="0.4", ls=":", lw=1.0, label=f"r_out = {law.r_out:g} (safe distance)"
    )
    bottom.axhline(
        law.R_out,
        color="blue",
        ls="--",
        lw=1.2,
        label=f"R_out = {law.R_out:g} (communication range)",
    )
    bottom.axhline(
        law.R_t, color="orange", ls=":", lw=1.0, label=f"R_t = {law.R_t:g} (CP band starts)"
    )
    top.set_ylabel("distance between followers [m]")
    bottom.set_ylabel("length of graph links [m]")
    bottom.set_xlabel("time [s]")
    top.set_title(
        "pairwise distances (collision avoidance)"
        + ("" if single else ": " + " vs ".join(r.label for r in runs)),
        fontsize=10,
    )
    bottom.set_title("neighbour distances (connectivity preservation)", fontsize=10)
    for ax in (top, bottom):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=2, loc="upper right")
        _lo, hi = ax.get_ylim()
        ax.set_ylim(0, hi * 1.3)  # room for the legend above the curves
    bottom.set_ylim(0, max(bottom.get_ylim()[1], law.R_out * 1.3))
    fig.tight_layout()
    return fig


def _closest_inset(ax: Any, runs: list[LoadedRun], law: Any, single: bool) -> None:
    """A zoom on the closest approach (early in most runs, invisible at the scale of the run)."""
    best = None
    for run in runs:
        dist = distance_matrix(run.traj.p)
        n = run.scenario.n
        if n < 2:
            return
        iu, ju = np.triu_indices(n, k=1)
        closest = dist[:, iu, ju].min(axis=1)
        k = int(np.argmin(closest))
        if best is None or closest[k] < best[0]:
            best = (float(closest[k]), float(run.traj.t[k]))
    if best is None:
        return
    t_end = float(runs[0].traj.t[-1])
    lo, hi = max(0.0, best[1] - 0.1 * t_end), min(t_end, best[1] + 0.1 * t_end)
    if hi - lo >= 0.5 * t_end:
        return
    inset = ax.inset_axes((0.17, 0.56, 0.27, 0.36))
    for c, run in enumerate(runs):
        tr = run.traj
        mask = (tr.t >= lo) & (tr.t <= hi)
        dist = distance_matrix(tr.p[mask])
        iu, ju = np.triu_indices(run.scenario.n, k=1)
        inset.plot(
            tr.t[mask],
            dist[:, iu, ju].min(axis=1),
            lw=1.5,
            color="k" if single else LOG_COLOURS[c % len(LOG_COLOURS)],
        )
    inset.axhline(2 * law.r, color="red", ls="--", lw=1.0)
    inset.set_title(f"closest pair, t = {lo:g}..{hi:g} s", fontsize=7)
    inset.tick_params(labelsize=6)
    inset.grid(True, alpha=0.3)


def fig_tracking(plt: Any, runs: list[LoadedRun]) -> Any:
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9.0, 7.0), sharex=True)
    single = len(runs) == 1
    for c, run in enumerate(runs):
        tr, sc = run.traj, run.scenario
        e_p, e_v = tracking_errors(tr, sc)
        if single:
            colours = _follower_colours(plt, sc.n)
            for i in range(sc.n):
                top.plot(tr.t, e_p[:, i], color=colours[i], lw=1.0, label=f"follower {i + 1}")
                bottom.plot(tr.t, e_v[:, i], color=colours[i], lw=1.0, label=f"follower {i + 1}")
        else:
            colour = LOG_COLOURS[c % len(LOG_COLOURS)]
            top.plot(
                tr.t, e_p.sum(axis=1), color=colour, lw=1.4, label=f"{run.label}: sum_i ||e_pi||"
            )
            bottom.plot(
                tr.t, e_v.sum(axis=1), color=colour, lw=1.4, label=f"{run.label}: sum_i ||e_vi||"
            )
    top.set_ylabel("position error ||p_i - p_0 - tau_pi|| [m]")
    bottom.set_ylabel("velocity error ||v_i - v_0 - tau_vi|| [m/s]")
    bottom.set_xlabel("time [s]")
    top.set_title("position tracking errors", fontsize=10)
    bottom.set_title("velocity tracking errors", fontsize=10)
    for ax in (top, bottom):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return fig


def link_codes(run: LoadedRun) -> np.ndarray:
    """(K+1, E) codes: 0 up, 1 up in the CP band, 2 out of range, 3 down by a link fault,
    4 an endpoint lost (the link state plus one: world/links.py; range takes precedence)."""
    tr, sc = run.traj, run.scenario
    if not len(sc.topology.edges):
        return np.zeros((len(tr.t), 0), dtype=int)
    d = edge_lengths(tr.p, sc.topology.edges)
    state = tr.link_state.astype(int)
    codes = np.where(state == 0, np.where(d >= sc.law.R_t, 1, 0), state + 1)
    return codes


def fig_links(plt: Any, runs: list[LoadedRun]) -> Any:
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    rows = len(runs)
    e = max(len(r.scenario.topology.edges) for r in runs)
    fig, axs = plt.subplots(
        rows, 1, figsize=(9.0, 1.2 + 0.35 * (e + runs[0].scenario.n) * rows + 0.8), squeeze=False
    )
    cmap = ListedColormap(STATE_COLOURS)
    for ax, run in zip(axs[:, 0], runs, strict=True):
        tr, sc = run.traj, run.scenario
        codes = link_codes(run)
        hears = [i for i in sc.topology.leader_links]
        leader = (
            np.where(tr.leader_up[:, [i - 1 for i in hears]], 0, 3)
            if hears
            else np.zeros((len(tr.t), 0))
        )
        lost = np.where(tr.active, 0, 4)
        grid = np.concatenate([codes, leader, lost], axis=1).T
        labels = (
            [f"link {a}-{b}" for a, b in sc.topology.edges]
            + [f"leader-{i}" for i in hears]
            + [f"follower {i} alive" for i in sc.ids]
        )
        t_end = float(tr.t[-1]) if len(tr.t) else 0.0
        ax.imshow(
            grid,
            aspect="auto",
            interpolation="nearest",
            cmap=cmap,
            vmin=-0.5,
            vmax=4.5,
            extent=(0.0, t_end, len(labels) - 0.5, -0.5),
        )
        ax.set_yticks(range(len(labels)))
        ax.set_yticklabels(labels, fontsize=7)
        ax.set_title(f"{run.label}: link states over time", fontsize=10)
        ax.set_xlabel("time [s]")
    handles = [Patch(color=STATE_COLOURS[i], label=STATE_LABELS[i]) for i in range(5)]
    fig.legend(handles=handles, loc="lower center", ncol=3, fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    return fig


def fig_control(plt: Any, runs: list[LoadedRun]) -> Any:
    fig, ax = plt.subplots(1, 1, figsize=(9.0, 4.5))
    single = len(runs) == 1
    for c, run in enumerate(runs):
        tr, sc = run.traj, run.scenario
        t = tr.t[:-1]
        mag = np.sqrt(np.sum(tr.u * tr.u, axis=-1))
        if single:
            colours = _follower_colours(plt, sc.n)
            for i in range(sc.n):
                ax.plot(t, mag[:, i], color=colours[i], lw=0.9, label=f"follower {i + 1}")
        else:
            colour = LOG_COLOURS[c % len(LOG_COLOURS)]
            ax.plot(
                t,
                mag.max(axis=1) if mag.size else t * 0,
                color=colour,
                lw=1.2,
                label=f"{run.label}: max_i ||u_i||",
            )
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("control effort ||u_i|| [m/s²]")
    ax.set_title("control input magnitude (u = u_f + u_ca + u_cp)", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return fig
