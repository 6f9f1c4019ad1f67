"""The command line of logs: ``formation run``'s recording flags, ``formation replay``,
``formation report``, ``formation info`` and ``formation log recover|info`` (docs/logs.md); the
log tools ``formation log filter|cat|doctor`` are in ``cli/logtools.py``.

``cli/main.py`` calls :func:`add_record_args`, :func:`record_options`,
:func:`on_running`, :func:`after_run` for ``formation run`` and :func:`add_log_commands` for the
rest; every failure to read a log is one line and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

# --------------------------------------------------------------------------------------------
# formation run: recording and the live view
# --------------------------------------------------------------------------------------------


def add_record_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("recording and live view (docs/logs.md)")
    g.add_argument(
        "--out",
        metavar="DIR",
        default=None,
        help="record into DIR/run.mcap (default: runs/<UTC time>-<scenario>/run.mcap)",
    )
    g.add_argument("--no-record", action="store_true", help="do not record the run")
    g.add_argument(
        "--split",
        type=float,
        default=None,
        metavar="S",
        help="write the log in segments of S seconds of simulated time, each a complete MCAP "
        "file: run_0000.mcap, run_0001.mcap, ... (default: the scenario's record.split_s; 0: one "
        "file)",
    )
    g.add_argument(
        "--split-mb",
        type=float,
        default=None,
        metavar="M",
        help="start a new segment once the open one holds M MB (default: record.split_mb)",
    )
    g.add_argument(
        "--max-chunks",
        type=int,
        default=None,
        metavar="N",
        help="start a new segment once a file holds N chunks: the bound on the recorder's memory "
        "(default 4096: a shorter log stays one file, run.mcap; 0: no bound)",
    )
    g.add_argument(
        "--live",
        action="store_true",
        help="serve the run to the Foxglove app over WebSocket on 127.0.0.1 while it goes "
        "(paced at --speed, default real time)",
    )
    g.add_argument(
        "--live-port",
        type=int,
        default=None,
        metavar="PORT",
        help="the live WebSocket port (default: a free one)",
    )
    g.add_argument(
        "--realtime", action="store_true", help="pace the run at simulated time = wall time"
    )
    g.add_argument(
        "--speed",
        type=float,
        default=None,
        metavar="X",
        help="pace the run at X simulated seconds per wall second (it only delays ticks; "
        "the numbers do not change)",
    )


def record_options(args: argparse.Namespace, scenario: Any) -> Any:
    """The RecordOptions of a ``formation run`` command line (None: neither recorded nor live)."""
    from formation.contract.errors import UserError
    from formation.orchestrator.recording import RecordOptions, default_record_path
    from formation.transport.ports import free_tcp_port

    if args.speed is not None and args.speed < 0:
        raise UserError(f"--speed {args.speed:g}: must be >= 0 (0: as fast as possible)")
    if args.no_record and args.out:
        raise UserError("--out and --no-record contradict each other")
    speed = args.speed if args.speed is not None else (1.0 if args.realtime or args.live else 0.0)
    path = None
    if not args.no_record:
        if args.out:
            out = Path(args.out)
            path = out / "run.mcap"
            if path.exists():
                raise UserError(
                    f"--out {args.out}: {path} already exists; choose another directory"
                )
            from formation.contract.segments import segment_files

            old = segment_files(out)
            if old:  # a log in segments is there (formation run --split)
                raise UserError(
                    f"--out {args.out}: {old[0]} already exists (a log in segments); choose "
                    "another directory"
                )
        else:
            path = default_record_path(scenario.name)
        writable_dir(path.parent, f"--out {args.out}" if args.out else "the default --out")
    live_port = None
    if args.live:
        try:
            __import__("foxglove")
        except ImportError:
            raise UserError(
                "--live needs foxglove-sdk: pip install 'formation-swarm[foxglove]'"
            ) from None
        live_port = args.live_port if args.live_port is not None else free_tcp_port()
    for flag, value in (("--split", args.split), ("--split-mb", args.split_mb)):
        if value is not None and not value >= 0:
            raise UserError(f"{flag} {value:g}: must be >= 0 (0: one file)")
        if value and args.no_record:
            raise UserError(f"{flag} and --no-record contradict each other")
    if args.max_chunks is not None and args.max_chunks < 0:
        raise UserError(f"--max-chunks {args.max_chunks}: must be >= 0 (0: no bound)")
    opts = RecordOptions(
        path=path,
        live_port=live_port,
        speed=speed,
        split_s=args.split,
        split_mb=args.split_mb,
        max_chunks=args.max_chunks,
    )
    if not opts.active and not speed:
        return None
    return opts


def writable_dir(path: Path, what: str) -> None:
    """Make the directory ``path`` (and its parents), or one line naming ``what`` and why: a
    file in its way, or a place one cannot write (``/proc/1/x``)."""
    import os

    from formation.contract.errors import UserError

    for at in (path, *path.parents):
        if at.exists() and not at.is_dir():
            raise UserError(f"{what}: {at} is a file, not a directory")
        if at.exists():
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{what}: cannot make the directory {path}: {exc.strerror}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise UserError(f"{what}: cannot write in {path}")


def _err(args: argparse.Namespace) -> Any:
    return sys.stderr if args.json else sys.stdout


def before_run(opts: Any, args: argparse.Namespace) -> None:
    """Where the run is recorded, and which channels (the Foxglove scene needs foxglove-sdk)."""
    if opts is not None and opts.path is not None:
        from formation.recorder.sinks import foxglove_available

        what = (
            "the raw channels, /metrics and the Foxglove scene"
            if foxglove_available()
            else "the raw channels and /metrics; no Foxglove scene "
            "(pip install 'formation-swarm[foxglove]')"
        )
        print(f"formation run: recording to {opts.path}: {what}", file=sys.stderr, flush=True)


def on_running(
    opts: Any, announce: Callable[[Any, float], None] | None
) -> Callable[[Any, float], None]:
    """The tick-0 callback: the given announcement, then the live URL (the server is up by then)."""
    from formation.orchestrator.recording import live_url

    def callback(keys: Any, startup_s: float) -> None:
        if announce is not None:
            announce(keys, startup_s)
        if opts is not None and opts.live_port is not None:
            from formation.recorder.metrics import LAYOUT

            ws, app = live_url(opts.live_host, opts.live_port)
            print(
                f"formation run: live on {ws} (Foxglove: open a connection to {ws}, or {app}); "
                f"a layout with the scene and plots of /metrics: {LAYOUT}",
                file=sys.stderr,
                flush=True,
            )

    return callback


def after_run(result: Any, opts: Any, args: argparse.Namespace) -> int:
    """Where the log is, what to run next; the run's exit code (5 if any message was lost)."""
    if opts is None or opts.path is None:
        return result.exit_code
    info = result.info
    out = _err(args)
    lost = info.get("messages_lost")
    from formation.contract.segments import segment_files

    # a log in segments (--split): run_0000.mcap, ... where run.mcap would be; the row's
    # 'recording' stays that name, which the log tools open as the whole set
    segments = [] if opts.path.exists() else [p.name for p in segment_files(opts.path.parent)]
    where = opts.path if not segments else opts.path.parent
    if segments:
        print(
            f"recording: {where}/ in {len(segments)} segments ({segments[0]} .. {segments[-1]})",
            file=out,
        )
    else:
        print(f"recording: {opts.path}", file=out)
    if info.get("recording_error"):
        print(f"formation run: RECORDING INCOMPLETE: {info['recording_error']}", file=sys.stderr)
        return result.exit_code
    if lost:
        print(
            f"formation run: RECORDING LOST {lost} MESSAGES of {info.get('messages_sent')}: "
            f"{info.get('lost_by_key')}",
            file=sys.stderr,
        )
        return result.exit_code
    if not info.get(
        "recording_complete"
    ):  # as the JSON says: never "none lost" for a log not checked to the end
        missing = [u for u in info.get("unverified") or [] if u.endswith("not received")]
        print(
            f"formation run: RECORDING INCOMPLETE: {info.get('messages_recorded')} messages "
            "recorded, but the count could not be checked to the end: "
            f"{'; '.join(missing) or 'no final counts'} (a process that did not reach the "
            "recorder: a hand-started follower needs the recorder's endpoint and --wait-recorder, "
            "docs/multi-host.md)",
            file=sys.stderr,
        )
        return result.exit_code
    print(
        f"  {info.get('messages_recorded')} of {info.get('messages_sent')} messages of the run "
        f"recorded, none lost (the file holds {info.get('log_messages_total')} with /metrics, "
        "/liveliness and the Foxglove scene)",
        file=out,
    )
    print(f"next: formation report {where}", file=out)
    return result.exit_code


def after_failure(opts: Any, logs: str | None = None) -> None:
    """Where a failed run's log so far and its processes' logs are."""
    if opts is not None and opts.path is not None:
        from formation.contract.segments import segment_files

        if opts.path.exists():
            print(f"formation run: the run's log so far: {opts.path}", file=sys.stderr)
        elif segment_files(opts.path.parent, opts.path.stem):
            print(f"formation run: the run's log so far: {opts.path.parent}/", file=sys.stderr)
    if logs:
        print(f"formation run: the processes' logs: {logs}", file=sys.stderr)


# --------------------------------------------------------------------------------------------
# formation replay / report / info / log
# --------------------------------------------------------------------------------------------


def add_log_commands(sub: Any) -> None:
    from formation.transport.options import add_zenoh_args

    p = sub.add_parser(
        "replay", help="republish a recorded run on Zenoh, or --verify its law offline"
    )
    p.add_argument("log", metavar="LOG", help="a run.mcap file")
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        metavar="X",
        help="the recorded pace (simulated time) times X; 0: as fast as possible (default 1)",
    )
    p.add_argument("--loop", action="store_true", help="start again at the end, until interrupted")
    p.add_argument(
        "--prefix",
        metavar="P",
        default=None,
        help="publish under another run: a run id (formation/P/...) or a key prefix with '/'",
    )
    p.add_argument(
        "--wait-for",
        metavar="KEYEXPR",
        default=None,
        help="wait for a liveliness token matching KEYEXPR before the first message, and "
        "until it is gone after the last one (a listener that must get everything)",
    )
    p.add_argument(
        "--wait-timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="deadline of each --wait-for wait (default 10 s)",
    )
    p.add_argument(
        "--verify",
        action="store_true",
        help="instead of publishing: check the log from end to end (numbering, pairing, "
        "every step of every active follower, the law, the world's own step; "
        "docs/logs.md) and exit 1 naming the first failure",
    )
    p.add_argument(
        "--tolerance",
        type=float,
        default=0.0,
        metavar="T",
        help="--verify: the largest difference allowed between the law re-run and the recorded "
        "controls and estimates (default 0: bit for bit; every other check is exact)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON line last")
    add_zenoh_args(p)
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser(
        "report",
        help="metrics and figures of run logs or trajectory files, or of one or two "
        "sweep directories",
    )
    p.add_argument(
        "logs",
        nargs="+",
        metavar="LOG",
        help="run.mcap files or .npz files of --trajectory (several: overlaid), or a sweep "
        "directory (two: compared)",
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        default=None,
        help="where the figures go (default: report/ next to the first log)",
    )
    p.add_argument(
        "--format",
        dest="fmt",
        choices=("png", "svg", "pdf"),
        default="png",
        help="the figures' file format (svg, pdf: vector figures; default png)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON line last")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("info", help="what a run log holds: channels, counts, duration, loss")
    p.add_argument("log", metavar="LOG")
    p.add_argument("--json", action="store_true", help="print one JSON line")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("log", help="log tools: recover, info, filter, cat, doctor")
    logsub = p.add_subparsers(dest="log_command", required=True, parser_class=type(p))
    q = logsub.add_parser(
        "recover", help="write a valid MCAP file from what is readable in a damaged one"
    )
    q.add_argument(
        "damaged",
        metavar="DAMAGED",
        help="a damaged MCAP file, or a run folder (or one segment) of a log in segments",
    )
    q.add_argument(
        "out",
        metavar="OUT",
        nargs="?",
        default=None,
        help="where to write the repaired file (default: in place, the damaged original kept "
        "as DAMAGED.damaged; a folder: every unfinished segment in place)",
    )
    q.add_argument("--json", action="store_true", help="print one JSON line")
    q.set_defaults(func=cmd_recover)
    q = logsub.add_parser("info", help="the same as formation info")
    q.add_argument("log", metavar="LOG")
    q.add_argument("--json", action="store_true", help="print one JSON line")
    q.set_defaults(func=cmd_info)
    from formation.cli.logtools import add_log_tools

    add_log_tools(logsub)  # filter, cat, doctor


def cmd_replay(args: argparse.Namespace) -> int:
    from formation.analysis.replay import replay
    from formation.analysis.verify import verify
    from formation.transport.options import options_from_args

    if args.verify:
        res = verify(args.log, args.tolerance)
        if res.platform_note:  # a log made elsewhere: one line, and every check still runs
            print(f"formation replay --verify: {res.platform_note}", file=sys.stderr, flush=True)
        if args.json:
            print(json.dumps(res.as_dict(), sort_keys=True))
        else:
            w = res.worst
            print(
                f"formation replay --verify {res.log}: {res.checked} of {res.expected} follower "
                f"steps re-computed ({res.followers} followers, {res.ticks} ticks), largest "
                f"difference {res.max_diff:.3g}"
                + (f" (follower {w.follower}, tick {w.tick}, {w.what})" if res.max_diff else "")
                + (f"; {res.late} late answers the world did not use" if res.late else "")
            )
            for i, p in res.per_follower.items():
                print(
                    f"  follower {i}: {int(p.ticks)} ticks, max |du| {p.u:.3g}, |dp0hat| "
                    f"{p.p0hat:.3g}, |dv0hat| {p.v0hat:.3g}"
                )
            print(
                "  checks: "
                + ", ".join(
                    f"{name} {n}"
                    + (f" ({res.failures[name]} FAILED)" if res.failures[name] else "")
                    for name, n in res.checks.items()
                )
            )
        if not res.ok:
            print(f"formation replay --verify: {res.first_failure}", file=sys.stderr)
            return 1
        return 0
    say = (
        (lambda line: print(line, file=sys.stderr, flush=True))
        if args.json
        else (lambda line: print(line, flush=True))
    )
    import signal

    stopped: list[int] = []

    def on_signal(signum: int, frame: Any) -> None:
        stopped.append(128 + signum)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    done = replay(
        args.log,
        options_from_args(args),
        speed=args.speed,
        loop=args.loop,
        prefix=args.prefix,
        wait_for=args.wait_for,
        wait_timeout_s=args.wait_timeout,
        say=say,
        stop=lambda: bool(stopped),
    )
    if args.json:
        print(json.dumps(done, sort_keys=True))
    else:
        print(
            f"formation replay: {done['messages']:,} messages published on {done['keys']} keys "
            f"under {done['prefix']}/ in {done['wall_s']:.2f} s"
            + (f" ({done['rounds']} rounds)" if args.loop else "")
        )
    return stopped[0] if stopped else 0


def cmd_report(args: argparse.Namespace) -> int:
    """One result row per log (``--json``: one line each, in the order given), then the figures."""
    from formation.analysis.report import report
    from formation.analysis.segments import is_run_folder
    from formation.cli.rows import print_row, summary_lines
    from formation.orchestrator.api import make_row

    if any(Path(p).is_dir() and not is_run_folder(Path(p)) for p in args.logs):  # sweeps
        from formation.analysis.sweep.report import print_sweep_report, report_sweeps

        sweeps = report_sweeps(args.logs, args.out)
        if args.json:
            print(json.dumps(sweeps, sort_keys=True, allow_nan=False))
        else:
            print_sweep_report(sweeps)
        return 0
    res = report(args.logs, args.out, args.fmt)
    for run in res.runs:
        row = make_row(run.scenario, "report", run.mode, 0, None, res.values(run))
        if args.json:
            print_row(row)
        else:
            print("\n".join([f"formation report {run.path}: {run.label}", *summary_lines(row)]))
    if not args.json:
        print(f"figures in {res.out}:")
        for f in res.figures:
            print(f"  {f}")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    """What a log holds; ``--json``: its result row (no metrics: ``formation report`` computes
    them) with the log's own fields after the row's."""
    from formation.analysis.logfile import log_info, open_log, print_info
    from formation.cli.rows import note_theorem1, print_row
    from formation.orchestrator.api import make_row

    info = log_info(args.log)
    log = open_log(args.log)
    note_theorem1("info", log.scenario)
    if args.json:
        values = {**info, "recording": info["log"], "recording_complete": info["complete"]}
        for key in (
            "scenario",
            "seed",
            "overrides",
            "faults",
            "followers",
            "dim",
            "dt",
        ):  # the row's inputs
            values.pop(key)
        print_row(make_row(log.scenario, "info", "run", 0, None, values))
    else:
        print_info(info)
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    from formation.analysis.repair import repair

    results = repair(args.damaged, args.out)
    for res in results:
        if args.json:
            print(json.dumps(res, sort_keys=True))
            continue
        how = (
            "the file was complete"
            if res["complete"]
            else f"stopped at the first unreadable record ({res['stopped_at']})"
        )
        kept = f" (the damaged file kept as {res['kept']})" if res["kept"] else ""
        print(
            f"formation log recover: {res['messages']:,} messages on {res['channels']} channels "
            f"(+ {res['metadata']} metadata records) from {res['src']} "
            f"({res['src_bytes']:,} bytes) written to {res['dst']}{kept}; {how}"
        )
    return 0
