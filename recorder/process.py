"""``python -m formation.recorder``: the recorder process of a run, around its node
(``recorder/core.py``).

``formation run`` starts it in parallel with the other processes (``orchestrator/recording.py``
gives its command line). It declares its subscribers, then its token ``alive/recorder``; the
orchestrator declares its own token (which the others wait for) only once it sees that one, and
every process of a recorded run also waits until it sees the recorder's token before it
publishes anything (``--wait-recorder``; docs/architecture.md, Zenoh pitfall 1). So the recorder
hears every message, hellos included.

How messages reach it: the world relays (``--relay``) each tick's lockstep messages in one
``world/relay`` message; the recorder subscribes to the other keys (events, faults, byes,
progress) itself. With ``--direct`` it subscribes to ``formation/<run>/**`` instead (a delivery
per message: costlier, docs/logs.md). Samples wait in Zenoh's queues and the node loop takes
them in batches every few milliseconds (``transport.node.BatchedQueue``).

It ends when every process's bye is in (the run's end), when the orchestrator has been gone
for a second, or on SIGTERM / SIGINT; it then takes what is still queued, writes the counts and
closes the file. Any message lost: reported loudly, exit code 5.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

from formation.contract.keys import (
    BUILDS,
    EVENTS,
    FAULTS,
    WORLD_PROGRESS,
    WORLD_RELAY,
    Keys,
    check_run_id,
    rel_bye,
    rel_heartbeat,
)
from formation.contract.scenario import scenario_from_dict
from formation.contract.segments import DEFAULT_MAX_CHUNKS, SplitRule
from formation.contract.version import build_info
from formation.recorder.core import FLUSH_EVERY_S, RecorderCore
from formation.transport.lifetime import StopRequested, die_with_parent, install_stop_signals
from formation.transport.node import BatchedQueue, DeadlinePassed, NodeLoop, PeerLeft
from formation.transport.options import add_zenoh_args, options_from_args
from formation.transport.runtime import Heartbeat, fail
from formation.transport.session import declare_token, open_session

PROG = "formation recorder"
ROLE = "recorder"
MODULE = "recorder"  # what formation run starts: python -m formation.recorder
EXIT_LOST = 5
NICE = 10  # once it listens, the recorder yields the CPU to the run's critical path (it has slack)
BATCH_S = 0.005  # how often the recorder takes what Zenoh has queued for it
# What the recorder subscribes to besides world/relay: the keys that are not relayed.
DIRECT_KEYS = (
    EVENTS,
    FAULTS,
    rel_bye("**"),
    WORLD_PROGRESS,
    BUILDS,
    rel_heartbeat("world"),
)
FIFO_DEPTH = (
    1 << 14
)  # samples Zenoh may queue for the recorder (beyond: backpressure, nothing dropped)
ORCHESTRATOR_GRACE_S = 1.0  # the orchestrator gone this long (its last messages in): the end

T = TypeVar("T")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Record a formation run into an MCAP file.")
    p.add_argument("--run", required=True, metavar="RUN_ID", help="the run id (the key prefix)")
    p.add_argument("--out", metavar="FILE.mcap", help="the MCAP file to write (must not exist)")
    p.add_argument(
        "--scenario-json",
        required=True,
        metavar="FILE",
        help="the scenario as run: a JSON file {source, raw} (written by formation run)",
    )
    p.add_argument("--summary", metavar="FILE.json", help="write the final counts here")
    p.add_argument(
        "--live-port",
        type=int,
        default=None,
        metavar="PORT",
        help="also serve the Foxglove channels over WebSocket on this port (0: any)",
    )
    p.add_argument(
        "--live-host", default="127.0.0.1", metavar="HOST", help="the live server's address"
    )
    p.add_argument(
        "--direct",
        action="store_true",
        help="subscribe to every key of the run (the world does not relay; costlier)",
    )
    p.add_argument(
        "--nice",
        type=int,
        default=NICE,
        metavar="N",
        help=f"lower the recorder's CPU priority by N (default {NICE}; 0: as the run's processes)",
    )
    p.add_argument(
        "--split-s",
        type=float,
        default=0.0,
        metavar="S",
        help="write the log in segments of S seconds of simulated time (run_0000.mcap, ...)",
    )
    p.add_argument(
        "--split-mb",
        type=float,
        default=0.0,
        metavar="M",
        help="write the log in segments of about M MB (run_0000.mcap, ...)",
    )
    p.add_argument(
        "--max-chunks",
        type=int,
        default=DEFAULT_MAX_CHUNKS,
        metavar="N",
        help="start a new segment once a file holds N chunks: the bound on the writer's memory "
        f"(default {DEFAULT_MAX_CHUNKS}; a shorter log stays one file; 0: no bound)",
    )
    p.add_argument("--join-timeout", type=float, default=10.0, metavar="S", help=argparse.SUPPRESS)
    p.add_argument("--die-with-parent", action="store_true", help=argparse.SUPPRESS)
    add_zenoh_args(p)
    return p


def run_recorder(args: argparse.Namespace) -> int:
    """Record the run until its end; the exit code (0, or 5 when messages were lost)."""
    if args.die_with_parent:
        die_with_parent()
    keys = Keys(check_run_id(args.run))
    spec = json.loads(Path(args.scenario_json).read_text())
    scenario = scenario_from_dict(
        spec["raw"], source=spec.get("source", "<scenario>"), applied=spec.get("overrides", ())
    )
    opts = options_from_args(args)
    loop = NodeLoop(events=BatchedQueue(BATCH_S, FIFO_DEPTH))
    install_stop_signals(loop.queue)
    live = None if args.live_port is None else (args.live_host, args.live_port)
    split = SplitRule(args.split_s, args.split_mb, args.max_chunks)
    core = RecorderCore(keys, scenario, out=args.out, live=live, split=split, direct=args.direct)
    with open_session(opts) as session:
        loop.session = session
        # Samples wait in Zenoh's own queues and are taken in batches every BATCH_S: one wake-up
        # for many messages (a wake-up per message cost ~50 us of CPU, more than the rest).
        record = guarded(core, core.on_sample)
        if args.direct:  # every key by itself (costs a delivery per message: docs/logs.md)
            loop.subscribe(keys.everything, record)
        else:
            for rel in (WORLD_RELAY, *DIRECT_KEYS):
                loop.subscribe(keys.at(rel), record)
        loop.subscribe_liveliness(keys.alive_all)
        loop.on_liveliness = guarded(core, core.on_liveliness)
        loop.every(FLUSH_EVERY_S, core.maybe_flush)
        token = declare_token(session, keys.alive(ROLE))
        # the orchestrator's sign that this loop runs (record.on_stall: docs/logs.md)
        heartbeat = Heartbeat(session, loop, keys, ROLE, lambda: int(core.latest_ns / core.dt_ns))
        if args.nice:
            try:  # from now on the run's own processes come first; the recorder catches up
                os.nice(args.nice)
            except OSError:
                pass
        if core.server is not None:
            print(f"{PROG}: live on ws://{args.live_host}:{core.server.port}", flush=True)
        build = build_info()
        core.start_metadata({"git_commit": build.commit, "sources": build.sources})
        note = record_until_the_end(loop, core, keys, args.join_timeout)
        loop.drain()
        if loop.stopped is not None:
            note = f"stopped by signal {loop.stopped - 128} before the run's end"
        elif note is not None:  # its log says why it ends early (docs/faults.md)
            print(f"{PROG}: {note}", file=sys.stderr, flush=True)
        loop.close()
        out = core.finish(note)
        del token, heartbeat
    out["log"] = args.out
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    out["recorder_cpu_s"] = round(ru.ru_utime + ru.ru_stime, 3)
    if args.summary:
        tmp = Path(args.summary + ".part")
        tmp.write_text(json.dumps(out, sort_keys=True))
        tmp.replace(args.summary)
    if out["messages_lost"]:
        print(
            f"{PROG}: LOST {out['messages_lost']} messages: {out['lost_by_key']}",
            file=sys.stderr,
            flush=True,
        )
        return EXIT_LOST
    return 0


def record_until_the_end(
    loop: NodeLoop, core: RecorderCore, keys: Keys, join_timeout: float
) -> str | None:
    """Until every bye is in; the note for the log when the run did not end so: the orchestrator
    gone (or never seen within the join deadline), or a stop request."""
    orchestrator = keys.alive("orchestrator")
    try:
        loop.run_until(
            lambda: orchestrator in loop.present or core.complete(),
            join_timeout,
            f"the orchestrator of run {keys.run_id}",
        )
        # The run's end has no deadline of its own: the orchestrator's token bounds it (present
        # here, or the run is complete already).
        loop.watch(orchestrator, "orchestrator", grace_s=ORCHESTRATOR_GRACE_S)
        loop.run_until(core.complete, None, "every process's bye (the run's end)")
    except DeadlinePassed as exc:
        return f"{exc} before the run's end"
    except PeerLeft:
        return "the orchestrator left before the run's end"
    except StopRequested:
        return None  # said by the caller, from loop.stopped
    return None


def guarded(core: RecorderCore, handle: Callable[[str, T], None]) -> Callable[[str, T], None]:
    """``handle``, with any exception counted and the first one said (never lose the count)."""
    errors: list[str] = []

    def run(key: str, value: T) -> None:
        try:
            handle(key, value)
        except Exception as exc:  # noqa: BLE001  a message that breaks the recorder: counted
            core.failures += 1
            if not errors:
                errors.append(f"{type(exc).__name__}: {exc}")
                print(f"{PROG}: error on a {key} message: {errors[0]}", file=sys.stderr, flush=True)

    return run


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return run_recorder(args)
    except Exception as exc:  # noqa: BLE001  one line, never a traceback in the log's place
        return fail(PROG, f"error: {type(exc).__name__}: {exc}", 1)


if __name__ == "__main__":
    sys.exit(main())
