"""``formation bench --scale``: N = 5 ... 100 (1,000 ticks at N >= 100), the two floors (bare,
and with the neighbours' messages) and the real run with totals (every process's peak RSS, CPU
per follower-tick, a clean shutdown), the scale targets, the table and a PNG of ticks/s against N
beside the floor."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any, TextIO

from formation.orchestrator.bench.measure import (
    TARGET_RATIO,
    default_ticks,
    measure_floor,
    measure_run,
)


def scale_ticks(n: int) -> int:
    """Ticks per run of ``--scale``: 1,000 from N = 100 on, else ``default_ticks`` (2000 at 5,
    1000 at 10, 500 at 20, 300 at 50)."""
    return 1000 if n >= 100 else default_ticks(n)


SCALE_NS = "5,10,20,50,100"
SCALE_TARGET_N = 100
SCALE_TARGET_TICKS = 1000
SCALE_TARGET_STARTUP_S = 10.0


def bench_scale(
    ns: list[int],
    ticks: int | None,
    log: TextIO,
    extra: tuple[tuple[str, str], ...] = (),
    repeat: int = 1,
) -> dict[str, Any]:
    """For every N: the floor, then the real run with totals, ``repeat`` times in turn (floor,
    run, floor, run, ...: a drift of the machine's speed hits both), keeping the best of each
    (a run is clean only if every repetition was). A failure at one N is recorded (its error
    line) and the bench goes on."""
    load_before = os.getloadavg()
    rows: dict[int, dict[str, Any]] = {}
    best_key = {
        "floor": "floor_ticks_per_s",
        "neighbour_floor": "neighbour_floor_ticks_per_s",
        "run": "ticks_per_s",
    }
    for n in ns:
        k = ticks or scale_ticks(n)
        row: dict[str, Any] = {"ticks": k, "repeat": repeat}
        errors = []
        clean = True
        for r in range(repeat):
            for part in ("floor", "neighbour_floor", "run"):
                print(
                    f"  N = {n}: {part.replace('_', ' ')} ({k} ticks)"
                    f"{f' #{r + 1}' if repeat > 1 else ''} ...",
                    file=log,
                    flush=True,
                )
                try:  # a failed floor does not stop the run from being measured, nor the reverse
                    got = (
                        measure_floor(n, k, extra=extra, neighbours=part == "neighbour_floor")
                        if part != "run"
                        else measure_run(n, k, extra, totals=True)
                    )
                except Exception as exc:  # noqa: BLE001 - a benchmark reports a failure and goes on
                    code = getattr(exc, "exit_code", None)
                    errors.append(
                        f"{part}: {type(exc).__name__}"
                        f"{'' if code is None else f' (exit {code})'}: {exc}"
                    )
                    row[f"{part}_error"] = errors[-1]
                    print(f"  N = {n}: {part} FAILED: {errors[-1]}", file=log, flush=True)
                    continue
                clean = clean and got.get("clean", True)
                if got[best_key[part]] > row.get(best_key[part], -1.0):
                    row.update(got)
        if "clean" in row:
            row["clean"] = clean
        if errors:
            row["error"] = "; ".join(errors)
        if row.get("ticks_per_s") and row.get("floor_ticks_per_s"):
            row["ratio"] = round(row["ticks_per_s"] / row["floor_ticks_per_s"], 3)
        if row.get("ticks_per_s") and row.get("neighbour_floor_ticks_per_s"):
            row["neighbour_ratio"] = round(
                row["ticks_per_s"] / row["neighbour_floor_ticks_per_s"], 3
            )
        print(
            f"         floor {row.get('floor_ticks_per_s')} ticks/s, neighbour floor "
            f"{row.get('neighbour_floor_ticks_per_s')}, run {row.get('ticks_per_s')} ticks/s, "
            f"start-up {row.get('startup_s')} s, total RSS {row.get('total_rss_mb')} MB, "
            f"load {os.getloadavg()[0]:.2f}",
            file=log,
            flush=True,
        )
        rows[n] = row
    return {
        "rows": rows,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "load_before": [round(x, 2) for x in load_before],
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "cpus": os.cpu_count(),
    }


def scale_targets(rows: dict[int, dict[str, Any]]) -> list[tuple[str, bool | None, str]]:
    """(target, met / missed / None if not measured, the figure) for ``--scale``."""
    out: list[tuple[str, bool | None, str]] = []
    big = rows.get(SCALE_TARGET_N)
    name = f"N = {SCALE_TARGET_N} starts, runs {SCALE_TARGET_TICKS:,} ticks and shuts down cleanly"
    if big is None or (big["ticks"] < SCALE_TARGET_TICKS and "run_error" not in big):
        out.append((name, None, "-" if big is None else f"only {big['ticks']} ticks asked"))
    elif "run_error" in big:
        out.append((name, False, big["run_error"]))
    else:
        out.append(
            (
                name,
                bool(big.get("clean")),
                "clean" if big.get("clean") else f"left alive: {big.get('left_alive')}",
            )
        )
    done = {n: r for n, r in rows.items() if "neighbour_ratio" in r}
    failed = [n for n, r in rows.items() if "error" in r]
    out.append(
        (
            f"ticks/s >= {TARGET_RATIO} x neighbour floor at every N",
            None
            if not done and not failed
            else (not failed and all(r["neighbour_ratio"] >= TARGET_RATIO for r in done.values())),
            ", ".join(
                [f"{n}: {r['neighbour_ratio']:.2f}" for n, r in done.items()]
                + [f"{n}: failed" for n in failed]
            ),
        )
    )
    name = f"startup < {SCALE_TARGET_STARTUP_S:g} s at N = {SCALE_TARGET_N}"
    if big is None:
        out.append((name, None, "-"))
    elif big.get("startup_s") is None:
        out.append((name, False, "did not reach tick 0" if "run_error" in big else "-"))
    else:
        out.append((name, big["startup_s"] < SCALE_TARGET_STARTUP_S, f"{big['startup_s']:.2f} s"))
    return out


def print_scale_table(report: dict[str, Any]) -> None:
    rows = report["rows"]
    print(
        f"formation bench --scale, {report['date']}: {report['cpus']} CPUs, load average "
        f"{' '.join(map(str, report['load_before']))} before, "
        f"{' '.join(map(str, report['load_after']))} after"
    )
    print(
        f"{'N':>4} {'ticks':>6} {'floor ticks/s':>14} {'nbr floor':>10} {'run ticks/s':>12} "
        f"{'ratio':>6} {'nbr ratio':>10} {'startup s':>10} {'total RSS MB':>13} "
        f"{'CPU us/fol.-tick':>17} {'clean':>6}"
    )
    for n, r in rows.items():

        def cell(key: str, width: int, fmt: str, r: dict[str, Any] = r) -> str:
            v = r.get(key)
            return f"{'-' if v is None else format(v, fmt):>{width}}"

        clean = "-" if "clean" not in r else ("yes" if r["clean"] else "NO")
        print(
            f"{n:>4} {r['ticks']:>6} {cell('floor_ticks_per_s', 14, '.1f')} "
            f"{cell('neighbour_floor_ticks_per_s', 10, '.1f')} {cell('ticks_per_s', 12, '.1f')} "
            f"{cell('ratio', 6, '.2f')} {cell('neighbour_ratio', 10, '.2f')} "
            f"{cell('startup_s', 10, '.2f')} "
            f"{cell('total_rss_mb', 13, '.1f')} "
            f"{cell('cpu_per_follower_tick_us', 17, '.0f')} {clean:>6}"
        )
        if "error" in r:
            print(f"      N = {n} FAILED: {r['error']}")
    for name, met, figure in scale_targets(rows):
        status = "not measured" if met is None else ("met" if met else "MISSED")
        print(f"  target {name}: {figure} ({status})")


def plot_scale(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report["rows"]
    fl = [(n, r["floor_ticks_per_s"]) for n, r in rows.items() if r.get("floor_ticks_per_s")]
    nf = [
        (n, r["neighbour_floor_ticks_per_s"])
        for n, r in rows.items()
        if r.get("neighbour_floor_ticks_per_s")
    ]
    rn = [(n, r["ticks_per_s"]) for n, r in rows.items() if r.get("ticks_per_s")]
    fig, ax = plt.subplots(figsize=(7, 5))
    if fl:
        ax.plot(*zip(*fl, strict=False), "o-", label="floor (bare two-hop lockstep)")
    if nf:
        ax.plot(
            *zip(*nf, strict=False),
            "^-",
            label="neighbour floor (and each agent hears its neighbours)",
        )
        ax.plot(
            [n for n, _ in nf],
            [TARGET_RATIO * v for _, v in nf],
            ":",
            color="grey",
            label=f"{TARGET_RATIO} x neighbour floor (target)",
        )
    if rn:
        ax.plot(*zip(*rn, strict=False), "s-", label="distributed run (grid formation)")
    for n, r in rows.items():
        if "error" in r:
            what = " and ".join(
                p.replace("_", " ")
                for p in ("floor", "neighbour_floor", "run")
                if f"{p}_error" in r
            )
            ax.axvline(n, color="red", alpha=0.4, label=f"N = {n}: {what} failed")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("followers N (one process each)")
    ax.set_ylabel("ticks/s")
    ax.set_title(
        f"formation bench --scale, {report['date']}, {report['cpus']} CPUs, "
        f"load {report['load_before'][0]:g}"
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
