"""The orchestrator's side of recording: what to record (``RecordOptions``), the recorder's
command line, waiting until it listens, and collecting its counts after the run.
The recorder itself is a node of its own (``recorder/process.py``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from formation.contract.errors import RunFailed
from formation.contract.keys import Keys
from formation.contract.scenario import Scenario
from formation.contract.segments import DEFAULT_MAX_CHUNKS, SplitRule
from formation.recorder.process import MODULE, ROLE  # noqa: F401  (MODULE: what distributed.py spawns)

if TYPE_CHECKING:
    from formation.orchestrator.launch import Child
    from formation.orchestrator.monitor import RunMonitor
    from formation.transport.events import EventQueue


@dataclass(frozen=True)
class RecordOptions:
    """What ``formation run`` records and shows: the MCAP path (None: no file), the live
    WebSocket port (None: no live view), and the pace (simulated s per wall s; 0: full speed)."""

    path: Path | None = None
    live_port: int | None = None
    live_host: str = "127.0.0.1"
    speed: float = 0.0
    direct: bool = False  # the recorder subscribes to every key (no world relay): for comparison
    # the log in segments (docs/logs.md): every split_s simulated seconds, at split_mb MB;
    # None: as the scenario's [record] table says (split_s, split_mb; 0: no split)
    split_s: float | None = None
    split_mb: float | None = None
    # a new file once one holds this many chunks (None: the recorder's default, 4096; 0: none)
    max_chunks: int | None = None

    @property
    def active(self) -> bool:
        return self.path is not None or self.live_port is not None

    def split(self, scenario: Scenario) -> SplitRule:
        """The split rule of the run: these options', else the scenario's ``[record]`` table's."""
        rec = scenario.record
        return SplitRule(
            rec.split_s if self.split_s is None else self.split_s,
            rec.split_mb if self.split_mb is None else self.split_mb,
            DEFAULT_MAX_CHUNKS if self.max_chunks is None else self.max_chunks,
        )


def live_url(host: str, port: int) -> tuple[str, str]:
    """The WebSocket URL and the Foxglove app link that opens it."""
    ws = f"ws://{host}:{port}"
    return ws, f"https://app.foxglove.dev/~/view?ds=foxglove-websocket&ds.url={ws}"


def default_record_path(scenario_name: str, base: Path | None = None) -> Path:
    """``runs/<UTC time>-<scenario>/run.mcap`` under the current directory (a suffix if taken)."""
    base = Path("runs") if base is None else base
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in scenario_name)[:60]
    candidate = base / f"{stamp}-{safe}"
    n = 2
    while candidate.exists():
        candidate = base / f"{stamp}-{safe}-{n}"
        n += 1
    return candidate / "run.mcap"


def recorder_args(
    keys: Keys,
    scenario: Scenario,
    opts: RecordOptions,
    work: Path,
    zenoh_args: list[str],
    join_timeout: float,
) -> tuple[list[str], Path]:
    """The recorder's command line (and where its summary will be)."""
    spec = work / "scenario.json"
    spec.write_text(
        json.dumps(
            {
                "source": scenario.source,
                "raw": dict(scenario.raw),
                "overrides": list(scenario.overrides),
            },
            default=str,
        )
    )
    summary = work / "recording.json"
    args = [
        "--run",
        keys.run_id,
        "--scenario-json",
        str(spec),
        "--summary",
        str(summary),
        "--join-timeout",
        f"{join_timeout:g}",
        *zenoh_args,
    ]
    if opts.path is not None:
        opts.path.parent.mkdir(parents=True, exist_ok=True)
        args += ["--out", str(opts.path.resolve())]
    if opts.live_port is not None:
        args += ["--live-port", str(opts.live_port), "--live-host", opts.live_host]
    if opts.direct:
        args.append("--direct")
    split = opts.split(scenario)
    if split.seconds:
        args += ["--split-s", repr(split.seconds)]
    if split.megabytes:
        args += ["--split-mb", repr(split.megabytes)]
    if split.chunks != DEFAULT_MAX_CHUNKS:
        args += ["--max-chunks", str(split.chunks)]
    return args, summary


def wait_ready(
    events: EventQueue,
    keys: Keys,
    child: Child,
    timeout_s: float,
    other_exit: Callable[[str, int], None],
    stopped_note: Callable[[], str] = lambda: "",
    since: float | None = None,
) -> None:
    """Until the recorder's token is visible (it listens). Other items are kept for later; the
    exit of another child ends the wait at once: ``other_exit(name, code)`` raises (every other
    process waits for the orchestrator's token, which comes only after this wait: none can
    have joined, and the run cannot start without it). At the deadline, ``stopped_note()``
    names the children stopped meanwhile (``Launcher.stopped_note``). The deadline counts from
    ``since`` (a ``time.monotonic``: the run's first spawn; None: now); once it has passed, this
    wait's own verdict comes first (a child's deadline, as long, counts from its start)."""
    name = child.name
    want = keys.alive(ROLE)
    kept = []
    end = (time.monotonic() if since is None else since) + timeout_s
    try:
        while True:
            late = time.monotonic() >= end
            item = None if late else events.get(end - time.monotonic())
            if item is None:
                raise RunFailed(
                    f"the recorder {child.state()} did not start listening within {timeout_s:g} s"
                    + stopped_note(),
                    3,
                )
            tag, key, payload = item
            if tag == "alive" and key == want and payload == b"put":
                kept.append(item)
                return
            if tag == "exit" and key == name:
                detail = " | ".join(child.last_lines(2)) or "(no output)"
                raise RunFailed(
                    f"the recorder exited with code {int(payload)} before the run started: "
                    f"{detail}",
                    1,
                )
            if tag == "exit":
                other_exit(key, int(payload))
            kept.append(item)
    finally:
        for item in kept:
            events.push(*item)


def collect(
    monitor: RunMonitor, name: str, summary: Path, opts: RecordOptions, timeout_s: float = 30.0
) -> dict[str, Any]:
    """After the orchestrator's bye: wait for the recorder to finish and read its counts (not
    for one that stalled, nor past its heartbeat's deadline: ``monitor.recorder_stalled``)."""
    end = time.monotonic() + timeout_s
    since = time.monotonic()
    from formation.transport.runtime import heartbeat_deadline

    deadline = heartbeat_deadline(monitor.scenario.run.loss_deadline_s)
    while name not in monitor.exited and monitor.recorder_stalled is None:
        silent = monitor.silent_for("recorder", since)
        if silent > deadline:
            monitor.recorder_stalled = (
                f"the recorder sent no heartbeat for {silent:.1f} s at the run's end: "
                "it is frozen or stalled"
            )
            break
        item = monitor.events.get(
            min(end, time.monotonic() + deadline - silent + 0.01) - time.monotonic()
        )
        if item is None:
            if time.monotonic() >= end:
                break
            continue
        monitor.handle(item)
    code = monitor.exited.get(name)
    info: dict[str, Any] = {"recording": None if opts.path is None else str(opts.path)}
    if summary.is_file():
        data = json.loads(summary.read_text())
        info.update(
            {
                k: data.get(k)
                for k in (
                    "messages_sent",
                    "messages_recorded",
                    "messages_lost",
                    "lost_by_key",
                    "unverified",
                    "scene_frames",
                    "recorder_cpu_s",
                    "log_messages_total",
                )
            }
        )
        info["recording_complete"] = bool(data.get("complete"))
        # what the recorder's gate kept out of its books, by cause (recorder/intake.py)
        info["recording_dropped_by_cause"] = data.get("dropped_by_cause", {})
    else:
        why = "did not finish in time" if code is None else f"exited with code {code}"
        stalled = monitor.recorder_stalled
        info.update(
            {
                "messages_sent": None,
                "messages_recorded": None,
                "messages_lost": None,
                "recording_complete": False,
                "recording_error": (stalled if stalled else f"the recorder {why}")
                + "; the log is incomplete"
                + (
                    f": repair it with 'formation log recover {opts.path} OUT'" if opts.path else ""
                ),
            }
        )
    return info
