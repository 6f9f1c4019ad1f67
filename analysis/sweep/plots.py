"""The figures of a sweep: each metric against each numeric swept key (placeholders included),
one line per level of the other keys, the mean over seeds with its 95 % confidence band
(Student's t); PNG and SVG by matplotlib's Agg backend (the ``report`` extra).

A sweep without a numeric key gets one figure per metric against its first key, as categories:
points with error bars, no line (categories have no order), labelled by what differs between
the levels (``labels.short_labels``; the no-fault level is ``none``). Axis labels name each
metric and its unit (``labels``). An interval of zero width (the seeds gave identical values)
is drawn as a hollow square and said in the footer; the footer says only what the figure
shows. Given two sweeps (``formation report A B``), each figure holds both: the first in solid
lines, the second dashed, labelled by the sweep's name.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from formation.analysis.sweep.labels import key_label, metric_label, short_labels
from formation.analysis.sweep.stats import CONFIDENCE
from formation.analysis.sweep.table import PointSummary
from formation.contract.campaign import Axis, fmt_label, same_value
from formation.contract.errors import UserError

STYLES = ("-", "--", ":", "-.")


@dataclass(frozen=True)
class SweepView:
    """What a figure needs of one sweep: its name, axes and summary."""

    name: str
    axes: tuple[Axis, ...]
    points: tuple[PointSummary, ...]
    seeds: int
    faults: tuple[str, ...] = ()  # the campaign's fault specs (a placeholder's axis label)


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend, or a UserError saying how to install it."""
    try:
        import matplotlib
    except ImportError:
        raise UserError(
            "the sweep's figures need matplotlib: pip install 'formation-swarm[report]' "
            "(or pip install matplotlib)"
        ) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.=-]+", "_", text).strip("_") or "x"


@dataclass
class Notes:
    """What one figure shows, gathered while drawing, for its footer."""

    band: bool = False
    bars: bool = False
    zero: int = 0  # points with an interval of zero width whose runs were identical
    equal: int = 0  # ... whose runs differed, but not in this metric
    single: int = 0  # points of one run (no interval)
    identical: set[int] = field(default_factory=set)  # n of the identical-run points

    def footer(self, seeds: str) -> str:
        if seeds == "1":  # one run per point: no mean, no interval
            return "one run per point: no interval"
        parts = [f"mean over seeds ({seeds} per point)"]
        if self.band:
            parts.append(f"band: {CONFIDENCE:.0%} CI of the mean (Student's t)")
        if self.bars:
            parts.append(f"bars: {CONFIDENCE:.0%} CI of the mean (Student's t)")
        if self.zero or self.equal:
            said = []
            if self.zero:
                runs = "/".join(str(n) for n in sorted(self.identical))
                said.append(f"n = {runs} identical runs, deterministic ({_points(self.zero)})")
            if self.equal:
                said.append(f"runs that differ, with this metric equal ({_points(self.equal)})")
            parts.append("□ interval of zero width: " + "; ".join(said))
        if self.single:
            parts.append(f"{_points(self.single)} of one run: no interval")
        return "; ".join(parts)


def _points(n: int) -> str:
    return f"{n} point{'s' if n > 1 else ''}"


def plot_sweeps(views: Sequence[SweepView], metrics: Sequence[str], out_dir: Path) -> list[Path]:
    """Every figure, written to ``out_dir`` as PNG and SVG; returns the PNGs' paths."""
    plt = pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    first = views[0]
    xs = [a for a in first.axes if a.numeric and len(a.values) > 1] or list(first.axes[:1])
    paths = []
    for metric in metrics:
        for x in xs:
            fig, ax = plt.subplots(figsize=(7.0, 4.5))
            notes = Notes()
            drawn = 0
            values: list[float] = []
            for style, view in zip(STYLES, views, strict=False):
                axis = next((a for a in view.axes if a.key == x.key), None)
                if axis is None:
                    continue
                drawn += _draw(
                    ax,
                    view,
                    axis,
                    metric,
                    style,
                    prefix=f"{view.name}: " if len(views) > 1 else "",
                    notes=notes,
                    values=values,
                )
            if not drawn:
                plt.close(fig)
                continue
            _y_range(ax, values, metric)
            ax.set_xlabel(key_label(x.key, first.faults))
            ax.set_ylabel(metric_label(metric), fontsize=9)
            ax.set_title(metric_label(metric).rsplit(" (", 1)[0], fontsize=11)
            seeds = ", ".join(f"{v.seeds}" for v in views)
            fig.text(0.01, 0.01, notes.footer(seeds), fontsize=7, color="0.35", wrap=True)
            handles, names = ax.get_legend_handles_labels()
            if handles and (len(handles) > 1 or any(v.axes[1:] for v in views)):
                ax.legend(fontsize=7, loc="best")
            if x.numeric and all(isinstance(v, int) for v in x.values):
                from matplotlib.ticker import MaxNLocator

                ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.grid(True, alpha=0.3)
            fig.tight_layout(rect=(0, 0.04, 1, 1))
            path = out_dir / f"{safe_name(metric)}-vs-{safe_name(x.key)}.png"
            fig.savefig(path, dpi=110)
            fig.savefig(path.with_suffix(".svg"))
            plt.close(fig)
            paths.append(path)
    return paths


def _y_range(ax: Any, values: Sequence[float], metric: str) -> None:
    """A constant metric (every point 0 collision ticks) on an axis around its value, not on
    matplotlib's +-0.04 of it; counts on whole numbers."""
    from matplotlib.ticker import MaxNLocator

    if values and max(values) == min(values):
        v = values[0]
        span = max(abs(v) * 0.1, 1.0)
        ax.set_ylim(-0.05 * span if v == 0 else v - span, v + span)
    if "tick" in metric.rsplit(".", 1)[-1]:
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))


def _groups(
    view: SweepView, x: Axis
) -> list[tuple[tuple[tuple[str, Any], ...], list[PointSummary]]]:
    """The points by level of the other axes, in the order they first appear."""
    others = [a for a in view.axes if a.key != x.key]
    groups: list[tuple[tuple[tuple[str, Any], ...], list[PointSummary]]] = []
    for p in view.points:
        level = tuple((a.key, p.value(a.key)) for a in others)
        for lv, members in groups:
            if all(same_value(a[1], b[1]) for a, b in zip(lv, level, strict=False)):
                members.append(p)
                break
        else:
            groups.append((level, [p]))
    return groups


def _level_label(view: SweepView, level: Sequence[tuple[str, Any]]) -> str:
    """A line's legend label: each other axis's short label of its level."""
    parts = []
    for key, value in level:
        axis = next(a for a in view.axes if a.key == key)
        short = short_labels(axis.values, fmt_label)
        index = next((i for i, v in enumerate(axis.values) if same_value(v, value)), None)
        text = short[index] if index is not None else fmt_label(value)
        parts.append(text if key == "fault" else f"{key}={text}")
    return ", ".join(parts)


def _draw(
    ax: Any,
    view: SweepView,
    x: Axis,
    metric: str,
    style: str,
    prefix: str,
    notes: Notes,
    values: list[float],
) -> int:
    """One line (numeric x) or one set of points with error bars (categories) per level of the
    other axes; returns how many were drawn."""
    groups = _groups(view, x)
    order = {fmt_label(v): i for i, v in enumerate(x.values)}
    drawn = 0
    for g, (level, members) in enumerate(groups):
        members.sort(key=lambda p: order.get(fmt_label(p.value(x.key)), 0))
        keep = [p for p in members if p.stats[metric].mean is not None]
        if not keep:
            continue
        stats = [p.stats[metric] for p in keep]
        if x.numeric:
            px = [float(p.value(x.key)) for p in keep]
        else:  # categories side by side, each group a little apart
            shift = (g - (len(groups) - 1) / 2.0) * min(0.12, 0.6 / max(len(groups), 1))
            px = [order.get(fmt_label(p.value(x.key)), 0) + shift for p in keep]
        mean = [float(s.mean) for s in stats if s.mean is not None]
        label = prefix + (_level_label(view, level) or metric_label(metric).rsplit(" (", 1)[0])
        with_ci = [i for i, s in enumerate(stats) if s.ci95_low is not None]
        low = [float(stats[i].ci95_low or 0.0) for i in with_ci]
        high = [float(stats[i].ci95_high or 0.0) for i in with_ci]
        values.extend(mean + low + high)
        if x.numeric:
            line = ax.plot(px, mean, style, marker="o", markersize=4, label=label)[0]
            color = line.get_color()
            if with_ci and any(h > lo for lo, h in zip(low, high, strict=False)):
                ax.fill_between(
                    [px[i] for i in with_ci], low, high, color=color, alpha=0.18, linewidth=0
                )
                notes.band = True
        else:
            bars = ax.errorbar(
                [px[i] for i in with_ci],
                [mean[i] for i in with_ci],
                yerr=[
                    [mean[i] - lo for i, lo in zip(with_ci, low, strict=False)],
                    [h - mean[i] for i, h in zip(with_ci, high, strict=False)],
                ],
                fmt="o",
                markersize=5,
                capsize=4,
                linestyle="none",
                label=label,
            )
            color = bars[0].get_color()
            rest = [i for i in range(len(keep)) if i not in with_ci]
            if rest:
                ax.plot([px[i] for i in rest], [mean[i] for i in rest], "o", color=color)
            if with_ci and any(h > lo for lo, h in zip(low, high, strict=False)):
                notes.bars = True
        zero = [i for i, lo, h in zip(with_ci, low, high, strict=False) if h == lo]
        if zero:
            ax.plot(
                [px[i] for i in zero],
                [mean[i] for i in zero],
                "s",
                markersize=9,
                markerfacecolor="none",
                markeredgecolor=color,
            )
            same = [i for i in zero if keep[i].identical]
            notes.zero += len(same)
            notes.equal += len(zero) - len(same)
            notes.identical.update(keep[i].jobs - keep[i].failed for i in same)
        notes.single += sum(1 for s in stats if s.n == 1)
        drawn += 1
    if not x.numeric:
        short = short_labels(x.values, fmt_label)
        rotate = max(len(t) for t in short) > 14
        ax.set_xticks(
            range(len(x.values)),
            short,
            fontsize=8,
            rotation=20 if rotate else 0,
            ha="right" if rotate else "center",
        )
        ax.set_xlim(-0.5, len(x.values) - 0.5)
    return drawn
