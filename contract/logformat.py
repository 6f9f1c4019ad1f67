"""The run log's format, shared by the recorder that writes it and the tools that read it.

A run log is an MCAP file (``docs/logs.md``): one msgpack channel per Zenoh key of the run,
``/liveliness``, the Foxglove channels, and the metadata records named here.

``LOG_FORMAT`` is the version of the file's layout (metadata ``formation.run`` ``format``), not
of the run's messages (``schema_version``, ``contract/messages/wire.py``): a change to what the
recorder writes bumps it once, and the readers (``analysis/logfile.py``) keep reading every
format in :data:`READABLE_FORMATS`, each by its own rules (:data:`FORMATS`).
"""

from __future__ import annotations

from dataclasses import dataclass

MAGIC = b"\x89MCAP0\r\n"
META_RUN = "formation.run"
META_SCENARIO = "formation.scenario"
META_RECORDING = "formation.recording"
META_BUILDS = "formation.builds"  # every process's build (version, commit, sources hash, host)
# every process's platform (contract/fingerprint.py: CPU kernel flags, libm, Python, numpy, maths)
META_PLATFORMS = "formation.platforms"
LIVELINESS_TOPIC = "/liveliness"
RAW_ENCODING = "msgpack"
LOG_FORMAT = "2"


@dataclass(frozen=True)
class LogFormat:
    """What one log format promises its readers (docs/logs.md, "Log formats").

    ``one_clock``: every log_time, publish_time and every timestamp inside the viewing channels
    (``/events``, ``/scene/*``, ``/metrics``) is simulated time from 0 (k dt); in format 1 the
    ``foxglove.Log`` timestamps of ``/events`` were the recorder's wall clock.
    ``foxglove_metrics``: ``/metrics`` keeps to Foxglove's JSON-schema rules (one type per field,
    no null: a missing value is a missing field) and carries the per-follower series
    (``followers``); format 1 had ``"type": ["number", "null"]`` fields, which Foxglove refuses.
    """

    name: str
    one_clock: bool
    foxglove_metrics: bool
    summary: str


FORMATS: dict[str, LogFormat] = {
    "1": LogFormat(
        "1",
        one_clock=False,
        foxglove_metrics=False,
        summary="/events stamped with the wall clock; /metrics with null values",
    ),
    "2": LogFormat(
        "2",
        one_clock=True,
        foxglove_metrics=True,
        summary="one clock, simulated time from 0; /metrics within Foxglove's JSON rules, "
        "with per-follower series",
    ),
}
READABLE_FORMATS = tuple(FORMATS)
