"""``formation bench``: ticks/s of real runs against the bare lockstep floor, measured in one go.

For each N (``--n 5,20,50``) it measures, one after the other on this machine:

* the floor: ``orchestrator/bench/floor.py``, a world-like process publishing tick k and N processes
  each answering it with one small msgpack message, with the run's Zenoh settings and join
  handshake; no law, no recording;
* the real thing: ``orchestrator.api.run`` (what ``formation run`` does) on a generated grid
  formation of N followers (spacing 8, grid edges, the leader heard by follower 1): its ticks/s
  (the world's loop), its start-up time to tick 0 (``startup_s``), and the peak RSS of its agent
  processes (``VmHWM`` of /proc/<pid>/status, sampled while the run goes: the largest of up to
  three agents).

It also reads the CPU time of every process between ticks K/10 and 9K/10 (utime + stime of
/proc/<pid>/stat at two progress reports), so each figure comes with where the CPU went.
``--ladder`` adds two floors in between (one message per agent; and the followers' real
decode + law + encode), ``--repeat R`` keeps the best of R, ``--zenoh-set`` tries a Zenoh
setting on floor and run alike.

It prints a table and, with ``--json``, one JSON line last. ``docs/benchmarks.md`` has the
figures measured here. This is a benchmark, not a test: it never fails on a missed target, it
says so. Figures move by tens of percent with the machine's load: compare only figures taken
in one run.

The package, by job:

* ``procfs``: sampling /proc (peak RSS, CPU time, whether a process is alive);
* ``measure``: one floor, one real run, the bench over several N, its targets and table, and
  the cost of recording (``measure_recording_cost``);
* ``scale``: ``--scale``, N = 5 ... 100 with totals, its targets, table and plot;
* ``floor``: the floors' processes (``python -m formation.orchestrator.bench.floor world|agent``).

The ``formation bench`` parser and command (the table, the ``--json`` lines) are ``cli/bench.py``.
The names below load on first use (a module ``__getattr__``): every floor process imports this
package, and loads neither numpy nor the bench for it (the floor is the bench's yardstick).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from formation.orchestrator.bench.measure import grid_scenario_dict, measure_recording_cost

__all__ = ["grid_scenario_dict", "measure_recording_cost"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from formation.orchestrator.bench import measure

        return getattr(measure, name)
    raise AttributeError(f"module 'formation.orchestrator.bench' has no attribute {name!r}")
