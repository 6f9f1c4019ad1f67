"""The command line of the log tools ``formation log filter|cat|doctor`` (docs/logs.md, "Log
tools"); ``cli/logs.py`` registers them beside ``log recover`` and ``log info``. Where the mcap
CLI has the same verb, its flags are aliases here (``mcap filter``: ``-o``, ``-y``, ``-n``,
``-s``/``--start-secs``, ``-e``/``--end-secs``, ``--start-nsecs``, ``--end-nsecs``; ``mcap
cat``: ``--topics`` with commas, ``--start-secs``, ``--end-secs``, ``--json``, which is always
on). Every failure to read a log is one line and exit code 2; ``doctor`` exits 1 on a failed
check.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any


def _time_args(q: argparse.ArgumentParser, short: bool) -> None:
    start = ["-s"] if short else []
    end = ["-e"] if short else []
    q.add_argument(
        "--start",
        *start,
        "--start-secs",
        dest="start",
        type=float,
        default=None,
        metavar="S",
        help="only messages at or after S seconds of simulated time",
    )
    q.add_argument(
        "--end",
        *end,
        "--end-secs",
        dest="end",
        type=float,
        default=None,
        metavar="S",
        help="only messages before S seconds of simulated time",
    )
    q.add_argument("--start-nsecs", type=int, default=None, metavar="NS", help=argparse.SUPPRESS)
    q.add_argument("--end-nsecs", type=int, default=None, metavar="NS", help=argparse.SUPPRESS)


def _topic_args(q: argparse.ArgumentParser, regex: bool) -> None:
    q.add_argument(
        "--topics",
        nargs="+",
        action="extend",
        default=[],
        metavar="GLOB",
        help="only these topics: globs on the whole topic or on the key after the run's prefix "
        "(world/state, 'agent/*/out', '/scene/*'); commas also separate them",
    )
    if regex:
        q.add_argument(
            "-y",
            "--include-topic-regex",
            action="append",
            default=[],
            metavar="REGEX",
            help="as mcap filter: topics matching REGEX (anchored) are included; repeatable",
        )
        q.add_argument(
            "-n",
            "--exclude-topic-regex",
            action="append",
            default=[],
            metavar="REGEX",
            help="as mcap filter: topics matching REGEX (anchored) are excluded; repeatable",
        )


def add_log_tools(logsub: Any) -> None:
    q = logsub.add_parser(
        "filter",
        help="a run log cut to some topics and a time window, keeping its metadata and "
        "attachments (so that info and --verify still read it)",
    )
    q.add_argument("src", metavar="IN", help="a run log (a run.mcap, or a run folder of segments)")
    q.add_argument("dst", metavar="OUT", nargs="?", default=None, help="the MCAP file to write")
    q.add_argument("-o", "--output", dest="output", default=None, metavar="OUT", help="= OUT")
    _topic_args(q, regex=True)
    _time_args(q, short=True)
    q.add_argument("--json", action="store_true", help="print one JSON line")
    q.set_defaults(func=cmd_filter)

    q = logsub.add_parser(
        "cat", help="every message as a JSON line, decoded (msgpack, JSON, protobuf)"
    )
    q.add_argument("log", metavar="LOG")
    _topic_args(q, regex=False)
    _time_args(q, short=False)
    q.add_argument("--json", action="store_true", help="(always: as mcap cat --json)")
    q.set_defaults(func=cmd_cat)

    q = logsub.add_parser(
        "doctor",
        help="check a log from its bytes up, one line per check; exit 1 if any fails",
    )
    q.add_argument("log", metavar="LOG")
    q.add_argument("--json", action="store_true", help="print one JSON line")
    q.set_defaults(func=cmd_doctor)


def _selection(args: argparse.Namespace) -> tuple[Any, Any]:
    from formation.analysis.filter import TimeWindow, TopicSelection, parse_topics
    from formation.contract.errors import UserError

    start, end = args.start, args.end
    if args.start_nsecs is not None:
        start = args.start_nsecs / 1e9
    if args.end_nsecs is not None:
        end = args.end_nsecs / 1e9
    for flag, value in (("--start", start), ("--end", end)):
        if value is not None and not value >= 0:
            raise UserError(f"{flag} {value:g}: must be >= 0 (seconds of simulated time)")
    if start is not None and end is not None and end <= start:
        raise UserError(f"--end {end:g} is not after --start {start:g}: the window is empty")
    topics = TopicSelection(
        parse_topics(args.topics),
        tuple(getattr(args, "include_topic_regex", ())),
        tuple(getattr(args, "exclude_topic_regex", ())),
    )
    return topics, TimeWindow(start, end)


def cmd_filter(args: argparse.Namespace) -> int:
    from formation.analysis.filter import filter_log
    from formation.contract.errors import UserError

    dst = args.dst or args.output
    if dst is None:
        raise UserError("formation log filter: give OUT (or -o OUT), the file to write")
    if args.dst and args.output and args.dst != args.output:
        raise UserError(f"OUT {args.dst} and -o {args.output}: two outputs; give one")
    topics, window = _selection(args)
    res = filter_log(args.src, dst, topics, window)
    if args.json:
        print(json.dumps(res.as_dict(), sort_keys=True))
    else:
        dropped = sum(res.dropped_run_messages.values())
        print(
            f"formation log filter: {res.messages:,} messages on {res.channels} channels "
            f"(+ {res.metadata} metadata records, {res.attachments} attachments) from {res.src} "
            f"written to {res.dst}; "
            + (
                f"{dropped:,} messages of the run left out, so --verify will not check it"
                if dropped
                else "every message of the run kept"
            )
        )
    return 0


def cmd_cat(args: argparse.Namespace) -> int:
    from formation.analysis.cat import cat_lines

    topics, window = _selection(args)
    out = sys.stdout
    for line in cat_lines(args.log, topics, window):
        out.write(line + "\n")
    return 0


def cmd_doctor(args: argparse.Namespace) -> int:
    from formation.analysis.doctor import FAIL, doctor

    verdicts = doctor(args.log)
    failed = [v for v in verdicts if v.status == FAIL]
    if args.json:
        print(
            json.dumps(
                {
                    "log": args.log,
                    "ok": not failed,
                    "checks": [v.__dict__ for v in verdicts],
                },
                sort_keys=True,
            )
        )
    elif len(verdicts) == 1 and failed:  # not an MCAP file: one line
        print(f"formation log doctor: {verdicts[0].detail}")
    else:
        print(f"formation log doctor {args.log}")
        for v in verdicts:
            print(v.line())
        print(
            f"verdict: {'FAIL' if failed else 'ok'} ({len(failed)} of {len(verdicts)} checks "
            "failed)"
        )
    return 1 if failed else 0
