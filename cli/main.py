"""``formation``: the command line. Each subcommand is a thin layer over a Python function.

Exit codes: 0 ok; 1 a process failed (``formation sweep``: a job failed); 2 bad input (scenario,
campaign, flags, files); 3 join timeout (or a refused build); 4 a follower lost under
``on_agent_loss = "abort"``; 5 messages lost in the recording; 6 an expectation of a sweep failed;
130/143 interrupted; 141 broken pipe.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

from formation.cli.rows import emit, note_theorem1, print_row, print_summary
from formation.contract.errors import UserError
from formation.transport.session import ConnectFailed

Command = Callable[[argparse.Namespace], int]


class BadFlag(UserError):
    """A command line argparse refuses: one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    """argparse that reports a bad flag in one line with exit code 2 (its default code)."""

    def error(self, message: str) -> NoReturn:
        raise BadFlag(f"{self.prog}: error: {message} (see {self.prog} --help)")


class _RunId(argparse.Action):
    """``--run-id ID``, checked as it is parsed: a bad id is one line naming the flag as typed
    (``--run-id``, or its abbreviation ``--run``), exit code 2."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        from formation.contract.keys import check_run_id

        try:
            setattr(namespace, self.dest, check_run_id(str(values), option_string or "--run-id"))
        except UserError as exc:
            parser.error(str(exc))


class _Version(argparse.Action):
    """``formation --version``: the build (contract/version.py), e.g.
    ``formation 0.1.0 (commit 230b16093a6d, sources 772e882b9c8c9ab0)``."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        from formation.contract.version import build_info

        print(f"formation {build_info().describe()}")
        parser.exit(0)


def add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "scenario",
        nargs="?",
        default=None,
        help="a scenario file or the name of a shipped one (default: paper-example-1)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario key by its dotted path, e.g. control.ca=false, run.dt=0.005",
    )
    p.add_argument(
        "--fault",
        dest="faults",
        action="append",
        default=[],
        metavar="SPEC",
        help='inject a fault, e.g. "cut link=1-2 t0=5 t1=10", "loss link=all p=0.1", '
        '"kill follower=3 t=20" (docs/faults.md)',
    )
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON line last")
    p.add_argument("--trajectory", metavar="FILE.npz", help="save the whole run as a .npz file")


def cmd_simulate(args: argparse.Namespace) -> int:
    from formation.cli.progress import ProgressDisplay
    from formation.contract.scenario import load_scenario
    from formation.orchestrator.api import choose_engine, simulate

    scenario = load_scenario(args.scenario, args.overrides, args.faults)
    args.loaded_scenario = scenario  # for the row of a failure after this point
    note_theorem1("simulate", scenario)
    engine = choose_engine(scenario, args.engine)  # bit-equal either way (docs/scaling.md)
    with ProgressDisplay(
        f"simulate {scenario.name}", scenario.run.dt, enabled=None if not args.json else False
    ) as progress:
        result = simulate(scenario, progress=progress, trajectory=args.trajectory, engine=engine)
    emit(
        result.row(),
        f"formation simulate {scenario.name} (in-process reference"
        f"{', batch engine' if engine == 'batch' else ''})",
        args.json,
    )
    if args.trajectory:
        print(f"trajectory: {args.trajectory}", file=sys.stderr)
    if result.error:
        print(f"formation simulate: {result.error}", file=sys.stderr)
    return result.exit_code


def add_engine_args(p: argparse.ArgumentParser) -> None:
    """``--engine auto|scalar|batch``, and its aliases ``--fast`` (batch), ``--no-fast`` (scalar);
    the last one given counts."""
    from formation.orchestrator.api import AUTO_BATCH_MIN_N, ENGINES

    p.add_argument(
        "--engine",
        choices=ENGINES,
        default="auto",
        help="scalar: one law call per follower; batch: every follower at once on arrays "
        f"(bit-equal); auto (the default): batch from {AUTO_BATCH_MIN_N} followers on",
    )
    p.add_argument(
        "--fast",
        dest="engine",
        action="store_const",
        const="batch",
        help="the same as --engine batch",
    )
    p.add_argument(
        "--no-fast",
        dest="engine",
        action="store_const",
        const="scalar",
        help="the same as --engine scalar",
    )


def cmd_run(args: argparse.Namespace) -> int:
    from formation.cli import logs as logcli  # recording
    from formation.cli.progress import ProgressDisplay
    from formation.contract.errors import RunFailed
    from formation.contract.scenario import load_scenario
    from formation.orchestrator.api import run
    from formation.transport.options import options_from_args

    links = [f"run.links={args.links}"] if args.links else []  # --links network
    scenario = load_scenario(args.scenario, [*args.overrides, *links], args.faults)
    args.loaded_scenario = scenario  # for the row of a failure after this point
    note_theorem1("run", scenario)
    zenoh = options_from_args(args, check_tls=False)
    record = logcli.record_options(
        args, scenario
    )  # recording: None with --no-record (and no --live)
    logcli.before_run(record, args)
    with ProgressDisplay(
        f"run {scenario.name}", scenario.run.dt, enabled=None if not args.json else False
    ) as progress:
        try:
            result = run(
                scenario,
                progress=progress,
                trajectory=args.trajectory,
                zenoh=zenoh,
                join_timeout_s=args.join_timeout,
                run_id=args.run_id,  # checked as parsed (_RunId)
                on_running=logcli.on_running(record, _announce_running),
                record=record,
                hosts=args.hosts,
                manual=_ids(args.manual, scenario.n),
                allow_version_mismatch=args.allow_version_mismatch,
                allow_platform_mismatch=args.allow_platform_mismatch,
            )
        except RunFailed as exc:
            print(f"formation run: {exc}", file=sys.stderr)
            logcli.after_failure(record, getattr(exc, "logs", None))
            if args.json:  # every key; what the run got to: ticks, losses, processes (run())
                from formation.orchestrator.api import make_row

                row = make_row(scenario, "run", "run", exc.exit_code, str(exc), exc.row_values)
                row.update(run_id=getattr(exc, "run_id", None), logs=getattr(exc, "logs", None))
                print_row(row)
            return exc.exit_code
    row = result.row()
    title = f"formation run {scenario.name} ({scenario.n} follower processes over Zenoh)"
    if not args.json:
        print_summary(row, title)
    if args.trajectory:
        print(f"trajectory: {args.trajectory}", file=sys.stderr)
    code = logcli.after_run(result, record, args)  # recording: the log, the next command; 5 on loss
    if args.json:
        print_row(row)  # last: the whole result, also when the recording is incomplete (exit 5)
    return code


def _ids(text: str | None, n: int) -> list[int]:
    """``--manual 3,4`` -> [3, 4], checked against the scenario's followers."""
    if not text:
        return []
    out = []
    for part in text.split(","):
        if not part.strip().isdigit() or not 1 <= int(part) <= n:
            raise UserError(f"--manual {text}: expected follower ids in 1..{n}, e.g. --manual 3,4")
        out.append(int(part))
    return out


def cmd_certs(args: argparse.Namespace) -> int:
    from formation.orchestrator.certs import make_certs

    for path in make_certs(args.dir, args.host, days=args.days):
        print(path)
    return 0


def _announce_running(keys: Any, startup_s: float) -> None:
    """One line on stderr once tick 0 has started: the run id to find its processes and keys."""
    print(
        f"formation run: {keys.run_id}: running (startup {startup_s:.2f} s)",
        file=sys.stderr,
        flush=True,
    )


def _node_command(module: str) -> Command:
    def command(args: argparse.Namespace) -> int:
        import importlib

        return int(importlib.import_module(module).main(args.rest))

    return command


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="formation",
        description="Time-varying formation tracking with CA and CP, one OS process per follower.",
    )
    parser.add_argument(
        "--version",
        action=_Version,
        nargs=0,
        help="print the package version, git commit and sources hash, and exit",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    p = sub.add_parser("simulate", help="run a scenario in one process (the reference)")
    add_scenario_args(p)
    add_engine_args(p)  # --engine, --fast / --no-fast (docs/scaling.md)
    p.set_defaults(func=cmd_simulate)
    from formation.cli.new import add_parser as add_new_parser

    add_new_parser(sub)  # formation new (docs/scaling.md)

    p = sub.add_parser("run", help="run a scenario as one OS process per follower over Zenoh")
    add_scenario_args(p)
    p.add_argument(
        "--join-timeout",
        type=float,
        default=None,
        metavar="S",
        help="how long every process may take to join (default: run.join_timeout_s)",
    )
    p.add_argument(
        "--links",
        choices=("emulated", "network"),
        default=None,
        help="the same as --set run.links=...: emulated (deterministic, the default) or "
        "network (the real network's drops between followers count too; docs/faults.md)",
    )
    p.add_argument(
        "--hosts",
        metavar="FILE",
        default=None,
        help="an inventory placing the world, leader and followers on hosts (docs/multi-host.md)",
    )
    p.add_argument(
        "--manual",
        metavar="IDS",
        default=None,
        help="followers started by hand (formation agent ...), e.g. 3,4: the run waits for them",
    )
    p.add_argument(
        "--run-id",
        action=_RunId,
        metavar="ID",
        default=None,
        help="the run id (the Zenoh key prefix formation/ID/...; default <scenario>-<random>)",
    )
    p.add_argument(
        "--allow-version-mismatch",
        action="store_true",
        help="let processes whose sources differ from this one's join, with a warning, when "
        "they speak this run's wire version (default: the run stops with exit code 3; "
        "docs/architecture.md, Join)",
    )
    p.add_argument(
        "--allow-platform-mismatch",
        action="store_true",
        help="let processes on another platform (CPU kernels, libm, Python, numpy) join, with a "
        "warning; the row's bit_comparable is then false (default: exit code 3 before tick 0; "
        "docs/model.md)",
    )
    from formation.transport.options import add_zenoh_args

    add_zenoh_args(p)
    from formation.cli.logs import add_log_commands, add_record_args  # recording

    add_record_args(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser(
        "certs", help="make a throwaway CA and TLS certificates for the hosts of a run"
    )
    p.add_argument("dir", help="where to write ca.pem and NAME.pem / NAME-key.pem")
    p.add_argument(
        "--host",
        action="append",
        default=[],
        metavar="NAME=ADDRESS",
        required=True,
        help="a host and the address the others reach it at (repeatable); NAME=local for one "
        "machine",
    )
    p.add_argument("--days", type=int, default=30, help="validity (default 30 days)")
    p.set_defaults(func=cmd_certs)

    from formation.cli.bench import add_parser as add_bench_parser

    add_bench_parser(sub)
    from formation.cli.sweep import add_parser as add_sweep_parser

    add_sweep_parser(sub)  # formation sweep (docs/experiments.md)
    add_log_commands(sub)  # recording: replay, report, info, log

    for role, module, text in (
        ("world", "formation.world.process", "the world process (started by formation run)"),
        ("leader", "formation.leader.process", "the leader process (started by formation run)"),
        (
            "agent",
            "formation.agent.process",
            "one follower process: formation agent --id I --run RUN ...",
        ),
    ):
        p = sub.add_parser(role, help=text, add_help=False)
        p.add_argument("rest", nargs=argparse.REMAINDER)
        p.set_defaults(func=_node_command(module))
    return parser


_NODE_MODULES = {
    "world": "formation.world.process",
    "leader": "formation.leader.process",
    "agent": "formation.agent.process",
}
_ROW_COMMANDS = {"simulate": "simulate", "run": "run", "report": None, "info": None}  # -> mode


def _kept_logs(exc: BaseException) -> None:
    """An interrupted ``formation run`` keeps its children's logs: say where."""
    logs = getattr(exc, "logs", None)  # (set by orchestrator.distributed on the way out)
    if logs:
        print(f"formation run: the processes' logs: {logs}", file=sys.stderr)


def _failure_row(
    argv: list[str], args: argparse.Namespace | None, exit_code: int, error: str
) -> None:
    """With ``--json``, the row of a command that failed (docs/results.md): also for a bad flag,
    a scenario that does not load, a log that cannot be read, an interrupted run."""
    command = (
        args.command if args is not None else next((a for a in argv if not a.startswith("-")), None)
    )
    if "--json" not in argv or command not in _ROW_COMMANDS or (args is not None and not args.json):
        return
    from formation.orchestrator.api import failure_row

    scenario = getattr(args, "loaded_scenario", None)
    inputs: dict[str, Any] = {}
    if scenario is None and args is not None and command in ("simulate", "run"):
        inputs = {"scenario": args.scenario, "overrides": list(args.overrides)}
    print_row(failure_row(scenario, command, _ROW_COMMANDS[command], exit_code, error, **inputs))


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in _NODE_MODULES:
        # argparse's REMAINDER does not take a first argument that looks like a flag
        # ('formation agent --id 1 ...'): hand the rest to the node's own parser directly.
        import importlib

        return int(importlib.import_module(_NODE_MODULES[argv[0]]).main(argv[1:]))
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except BadFlag as exc:
        print(exc, file=sys.stderr)
        _failure_row(argv, None, exc.exit_code, str(exc))
        return exc.exit_code
    from formation.transport.lifetime import StopRequested

    try:
        return int(args.func(args))
    except UserError as exc:
        print(f"formation: error: {exc}", file=sys.stderr)
        _failure_row(argv, args, exc.exit_code, str(exc))
        return exc.exit_code
    except ConnectFailed as exc:
        print(f"formation: {exc}", file=sys.stderr)
        _failure_row(argv, args, ConnectFailed.exit_code, str(exc))
        return ConnectFailed.exit_code
    except StopRequested as exc:  # SIGTERM during 'formation run': 143, no traceback
        _kept_logs(exc)
        _failure_row(argv, args, exc.code, "interrupted (SIGTERM)")
        return exc.code
    except KeyboardInterrupt as exc:
        _kept_logs(exc)
        _failure_row(argv, args, 130, "interrupted (SIGINT)")
        return 130
    except BrokenPipeError:
        # The reader of our output went away (formation ... | head): stop quietly.
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
