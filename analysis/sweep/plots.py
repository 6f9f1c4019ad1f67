"""The figures of a sweep: each metric against each numeric swept key, one line per level of the
other keys, the mean over seeds with its 95 % confidence band (Student's t), PNG by matplotlib's
Agg backend (the ``report`` extra).

A sweep without a numeric key gets one figure per metric against its first key, as categories
with error bars. Given two sweeps (``formation report A B``), each figure holds both: the first
in solid lines, the second dashed, labelled by the sweep's name.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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


def plot_sweeps(views: Sequence[SweepView], metrics: Sequence[str], out_dir: Path) -> list[Path]:
    """Every figure, written to ``out_dir``; returns their paths."""
    plt = pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    first = views[0]
    xs = [a for a in first.axes if a.numeric and len(a.values) > 1] or list(first.axes[:1])
    paths = []
    for metric in metrics:
        for x in xs:
            fig, ax = plt.subplots(figsize=(7.0, 4.5))
            drawn = 0
            for style, view in zip(STYLES, views, strict=False):
                axis = next((a for a in view.axes if a.key == x.key), None)
                if axis is None:
                    continue
                drawn += _draw(
                    ax, view, axis, metric, style, prefix=f"{view.name}: " if len(views) > 1 else ""
                )
            if not drawn:
                plt.close(fig)
                continue
            ax.set_xlabel(x.key)
            ax.set_ylabel(metric)
            seeds = ", ".join(f"{v.seeds}" for v in views)
            ax.set_title(f"{metric} against {x.key}", fontsize=11)
            fig.text(
                0.01,
                0.01,
                f"mean over seeds ({seeds} per point); band: {CONFIDENCE:.0%} CI (Student's t)",
                fontsize=7,
                color="0.35",
            )
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7, loc="best")
            ax.grid(True, alpha=0.3)
            fig.tight_layout(rect=(0, 0.03, 1, 1))
            path = out_dir / f"{safe_name(metric)}-vs-{safe_name(x.key)}.png"
            fig.savefig(path, dpi=110)
            plt.close(fig)
            paths.append(path)
    return paths


def _draw(ax: Any, view: SweepView, x: Axis, metric: str, style: str, prefix: str) -> int:
    """One line per level of the other axes; returns how many were drawn."""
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
    drawn = 0
    for level, members in groups:
        order = {fmt_label(v): i for i, v in enumerate(x.values)}
        members.sort(key=lambda p: order.get(fmt_label(p.value(x.key)), 0))
        pos = [
            p.value(x.key) if x.numeric else order.get(fmt_label(p.value(x.key)), 0)
            for p in members
        ]
        stats = [p.stats[metric] for p in members]
        keep = [i for i, s in enumerate(stats) if s.mean is not None]
        if not keep:
            continue
        label = prefix + (", ".join(f"{k}={fmt_label(v)}" for k, v in level) or metric)
        px = [pos[i] for i in keep]
        mean = [stats[i].mean for i in keep]
        line = ax.plot(px, mean, style, marker="o", markersize=4, label=label)[0]
        band = [i for i in keep if stats[i].ci95_low is not None]
        if band:
            ax.fill_between(
                [pos[i] for i in band],
                [stats[i].ci95_low for i in band],
                [stats[i].ci95_high for i in band],
                color=line.get_color(),
                alpha=0.18,
                linewidth=0,
            )
        drawn += 1
    if not x.numeric:
        ax.set_xticks(range(len(x.values)), [fmt_label(v) for v in x.values], fontsize=8)
    return drawn
