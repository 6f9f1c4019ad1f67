"""``formation sweep CAMPAIGN [--out DIR] [--jobs J] [--resume] [--cluster ADDRESS] [--json]``
(docs/experiments.md): a thin layer over ``orchestrator.campaign.run_sweep``.

Exit codes: 0 every job ran and every expectation holds; 1 a job failed (its row is kept);
6 an expectation failed (the rows are named); 2 a bad campaign file or flag; 130 / 143
interrupted (the finished jobs keep their results: ``--resume`` runs the rest).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from typing import Any


def add_parser(sub: Any) -> None:
    from formation.contract.campaign import shipped_campaigns

    p = sub.add_parser(
        "sweep", help="run a campaign: scenarios x grid x seeds, tables, statistics, plots"
    )
    p.add_argument(
        "campaign",
        metavar="CAMPAIGN",
        help=f"a campaign file or the name of a shipped one ({', '.join(shipped_campaigns())})",
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        default=None,
        help="the sweep directory (default: sweeps/<UTC time>-<campaign>)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        metavar="J",
        help="jobs at once on this machine (default: the CPU count in simulate mode, 1 in run "
        "mode)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the jobs of --out DIR that already have a result (same scenario, mode and "
        "code); run the others",
    )
    p.add_argument(
        "--cluster",
        metavar="ADDRESS",
        default=None,
        help="send the jobs to a Dask distributed scheduler, e.g. tcp://HOST:8786 (the cluster "
        "extra; run mode: workers started with --resources run=1, docs/experiments.md)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress display on stderr")
    p.add_argument(
        "--json",
        action="store_true",
        help="print one JSON line last: what ran, where the files are",
    )
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args: argparse.Namespace) -> int:
    from formation.orchestrator.campaign import run_sweep
    from formation.transport.lifetime import StopRequested

    def on_term(signum: int, frame: Any) -> None:
        raise StopRequested(143)

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        outcome = run_sweep(
            args.campaign,
            out=args.out,
            jobs=args.jobs,
            resume=args.resume,
            cluster=args.cluster,
            progress=False if args.no_progress else None,
        )
    except KeyboardInterrupt:
        return 130
    except StopRequested as exc:
        return exc.code
    finally:
        signal.signal(signal.SIGTERM, previous)
    out = sys.stderr if args.json else sys.stdout
    c = outcome.campaign
    print(
        f"formation sweep {c.name}: {len(outcome.rows)} jobs ({outcome.ran} ran, "
        f"{outcome.skipped} from before), {len(outcome.failed)} failed; {c.mode} mode, "
        f"{outcome.where}",
        file=out,
    )
    for verdict in outcome.verdicts:
        print(f"  expect  {verdict.describe()}", file=out)
    for path in outcome.tables:
        print(f"  table   {path}", file=out)
    if outcome.figures:
        print(f"  figures {len(outcome.figures)} in {outcome.out_dir / 'plots'}", file=out)
    for note in outcome.notes:
        print(f"  note    {note}", file=out)
    for row in outcome.failed:
        print(
            f"formation sweep: job {row['job']} failed (exit {row['exit_code']}): "
            f"{row.get('error')}",
            file=sys.stderr,
        )
    for failure in outcome.expectation_failures:
        print(f"formation sweep: {failure.describe()}", file=sys.stderr)
    if args.json:
        print(json.dumps(outcome.as_json(), sort_keys=True, allow_nan=False))
    return outcome.exit_code
