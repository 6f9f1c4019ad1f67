"""Result rows on the command line: one strict JSON line (``--json``) or a short human summary.

The row itself is built by ``orchestrator.api`` (``RunResult.row``, ``failure_row``,
``make_row``); docs/results.md defines every field.
"""

from __future__ import annotations

import json
from typing import Any


def print_summary(row: dict[str, Any], title: str) -> None:
    """A short human summary of a result row (docs/results.md)."""
    print("\n".join([title, *summary_lines(row)]))


def _num(value: Any, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def summary_lines(row: dict[str, Any]) -> list[str]:
    """The human lines of a row's metrics (``formation simulate``, ``run`` and ``report``)."""
    pair = row.get("min_pair")
    lines = [f"  inputs               {inputs_line(row)}"] if row.get("seed") is not None else []
    lines += [
        f"  ticks                {row['ticks_done']}"
        + (f" of {row['ticks']}" if row.get("ticks") not in (None, row["ticks_done"]) else ""),
        f"  min pair distance    {_num(row['min_pair_distance'], '.4f')}"
        + (
            f" (followers {pair[0]}-{pair[1]} at tick {row['min_pair_tick']})"
            if pair
            else " (one follower: no pair)"
        ),
        f"  collision ticks      {row['collision_ticks']}",
        f"  max link length      {_num(row['max_link_length'], '.4f')}",
        f"  out-of-range ticks   {row['out_of_range_edge_ticks']}  (edge-ticks with d >= R_out)",
        f"  final pos error      {row['final_pos_error']:.6f}  (sum_i ||e_pi||)",
        f"  final vel error      {row['final_vel_error']:.6f}  (sum_i ||e_vi||)",
        f"  max control jump     {row['max_control_jump']:.4f}",
    ]
    if row.get("wall_s") is not None:
        lines.append(f"  wall time            {row['wall_s']:.3f} s")
    for key in ("ticks_per_s", "startup_s", "messages_dropped"):
        if row.get(key) is not None:
            lines.append(f"  {key.replace('_', ' '):<20} {row[key]}")
    down = row.get("link_down_edge_ticks") or {}
    if any(down.values()):
        lines.append(
            "  link down edge-ticks "
            + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in down.items())
        )
    if row.get("network_drops"):  # network links: per path sender->receiver (docs/faults.md)
        lines.append(
            "  network drops        "
            + ", ".join(f"{k} {v}" for k, v in row["network_drops"].items())
            + "  (ticks a law went without a neighbour's data, apart from the link model's)"
        )
    if row.get("cpu_saturated_ticks") is not None and row.get("network_drops"):
        lines.append(
            f"  CPU saturated        {row['cpu_saturated_ticks']} of {row['cpu_measured_ticks']} "
            f"ticks; network drops then: {row['network_drops_while_saturated']}"
        )
    if row.get("leader_link_down_ticks"):
        lines.append(f"  leader link down     {row['leader_link_down_ticks']} follower-ticks")
    for view, text in (("range", "by range"), ("any", "by any cause")):
        c = (row.get("connectivity") or {}).get(view)
        if c and (c["disconnected_ticks"] or c["edges_ever_down"]):
            edge = c["longest_down_edge"]
            lines.append(
                f"  graph {text:<14} disconnected {c['disconnected_ticks']} ticks "
                f"({c['disconnected_s']:g} s); {c['edges_ever_down']} edges ever down, longest "
                f"{c['longest_down_ticks']} ticks"
                + (
                    f" (link {edge[0]}-{edge[1]} from tick {c['longest_down_from_tick']})"
                    if edge
                    else ""
                )
            )
    for item in row.get("followers_lost") or []:
        lines.append(f"  follower {item['follower']} lost at tick {item['tick']}: {item['cause']}")
    for item in row.get("followers_rejoined") or []:
        lines.append(f"  follower {item['follower']} rejoined at tick {item['tick']}")
    for item in row.get("estimator_reconverge_s") or []:
        per = ", ".join(
            f"{i}: {'never' if s is None else f'{s:.2f} s'}"
            for i, s in item["reconverge_s"].items()
        )
        lines.append(f"  estimates re-converged after the heal at {item['healed_at_s']:g} s: {per}")
    return lines


def inputs_line(row: dict[str, Any]) -> str:
    """What a run was given, in one line: seed, overrides, faults (a row's inputs)."""
    from formation.contract.faults import Fault

    parts = [f"seed {row['seed']}"]
    parts += [f"--set {o}" for o in row.get("overrides") or []]
    parts += [f"fault {Fault.from_dict(f).describe()}" for f in row.get("faults") or []]
    return "; ".join(parts)


def emit(row: dict[str, Any], title: str, as_json: bool) -> None:
    """The row as one strict JSON line (``--json``), or the human summary."""
    if as_json:
        print_row(row)
    else:
        print_summary(row, title)


def print_row(row: dict[str, Any]) -> None:
    """One result row, one line of strict JSON on stdout (no NaN, no Infinity)."""
    print(json.dumps(row, allow_nan=False), flush=True)


def note_theorem1(command: str, scenario: Any) -> None:
    """One line on stderr when the scenario lies outside Theorem 1's sufficient conditions
    (``analysis.theorem``); the command goes ahead."""
    import sys

    from formation.analysis.theorem import check_theorem1

    line = check_theorem1(scenario).line(scenario.name)
    if line is not None:
        print(f"formation {command}: {line}", file=sys.stderr, flush=True)
