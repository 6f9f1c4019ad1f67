"""What a figure calls each metric and each swept key: a name a reader knows, and its unit.

The metrics are the result row's (docs/results.md); lengths are in the scenario's unit of
length, written m, times in simulated seconds. A column not in the table is shown by its own
name. ``window.X`` is X over the scenario's ``[metrics]`` window.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Label:
    """A metric's or a key's name on a figure, and its unit ("" for a count or a flag)."""

    name: str
    unit: str = ""

    def text(self) -> str:
        return f"{self.name} ({self.unit})" if self.unit else self.name


METRICS: dict[str, Label] = {
    "ticks_done": Label("ticks run", "ticks"),
    "min_pair_distance": Label("closest approach, min ‖p_i − p_j‖", "m"),
    "min_pair_tick": Label("tick of the closest approach", "tick"),
    "collision_ticks": Label("ticks with a collision (d < 2r)", "ticks"),
    "max_link_length": Label("longest link, max ‖p_i − p_j‖ over the edges", "m"),
    "out_of_range_edge_ticks": Label("edge-ticks at or beyond R_out", "edge-ticks"),
    "final_pos_error": Label("final Σ‖e_p‖", "m"),
    "final_vel_error": Label("final Σ‖e_v‖", "m/s"),
    "max_control_jump": Label("largest control jump |Δu|", "m/s²"),
    "link_down_edge_ticks.range": Label("edge-ticks down by range", "edge-ticks"),
    "link_down_edge_ticks.fault": Label("edge-ticks down by a fault", "edge-ticks"),
    "link_down_edge_ticks.endpoint_lost": Label("edge-ticks down, an end lost", "edge-ticks"),
    "leader_link_down_ticks": Label("follower-ticks cut from the leader", "ticks"),
    "estimator_error_final": Label("final Σ‖p̂0 − p0‖ (leader estimates)", "m"),
    "pos_error_trend": Label("trend of Σ‖e_p‖ over the last half", "m/s"),
    "pos_error_growing": Label("share of runs with Σ‖e_p‖ still growing at the end"),
    "max_pos_error": Label("max Σ‖e_p‖", "m"),
    "max_vel_error": Label("max Σ‖e_v‖", "m/s"),
    "max_estimator_error": Label("max Σ‖p̂0 − p0‖", "m"),
}
for _view in ("range", "any"):
    METRICS[f"connectivity.{_view}.disconnected_ticks"] = Label(
        f"ticks the graph was split ({_view})", "ticks"
    )
    METRICS[f"connectivity.{_view}.disconnected_s"] = Label(
        f"time the graph was split ({_view})", "s"
    )
    METRICS[f"connectivity.{_view}.longest_down_ticks"] = Label(
        f"longest run of one edge down ({_view})", "ticks"
    )

KEYS: dict[str, Label] = {
    "run.dt": Label("control period dt", "s"),
    "run.T": Label("duration T", "s"),
    "run.integrator": Label("integrator"),
    "control.ca": Label("collision avoidance (CA)"),
    "control.cp": Label("connectivity preservation (CP)"),
    "metrics.after_s": Label("window from", "s"),
    "fault": Label("fault"),
    "scenario": Label("scenario"),
}


def metric_label(metric: str) -> str:
    """``final_pos_error`` -> ``final Σ‖e_p‖ (m)``; ``window.X`` -> X's label, in the window."""
    if metric.startswith("window."):
        inner = METRICS.get(metric[len("window.") :])
        if inner is not None:
            return Label(f"{inner.name}, in the window", inner.unit).text()
    return METRICS.get(metric, Label(metric)).text()


def key_label(key: str, fault_specs: Sequence[str] = ()) -> str:
    """A swept key's axis label: the table's, or for a placeholder the fault it fills
    (``d in "delay link=all ticks={d}"``), else the key itself."""
    if key in KEYS:
        return KEYS[key].text()
    holders = [f for f in fault_specs if "{" + key + "}" in f]
    if holders:
        unit = " (ticks)" if f"ticks={{{key}}}" in holders[0] else ""
        return f"{key} in “{holders[0]}”{unit}"
    return key


def short_labels(values: Sequence[Any], text: Any) -> list[str]:
    """Each level's label with what the levels share left out, the no-fault level named
    ``none``. Levels are grouped by their first word (a fault's kind): within a group of
    several, the words all of them share are left out (``delay link=1-2,... ticks=1`` ->
    ``delay ticks=1``), and the kind itself too when every level has the same one (``ticks=1``).
    A word still longer than 24 characters is cut with an ellipsis. ``text`` writes a value as
    text (``fmt_label``)."""
    texts = [text(v) for v in values]
    words = [t.split() for t in texts]
    named = [w for w, t in zip(words, texts, strict=False) if t not in ("", "none") and w]
    kinds = {w[0] for w in named}
    out = []
    for w, t in zip(words, texts, strict=False):
        if t in ("", "none") or not w:
            out.append("none")
            continue
        same_kind = [x for x in named if x[0] == w[0]]
        common = set.intersection(*(set(x) for x in same_kind)) if len(same_kind) > 1 else set()
        if len(kinds) > 1:
            common.discard(w[0])
        kept = [x if len(x) <= 24 else x[:23] + "…" for x in w if x not in common]
        out.append(" ".join(kept) or t)
    return out
