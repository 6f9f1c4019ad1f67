"""The run log's format, shared by the recorder that writes it and the tools that read it.

A run log is an MCAP file (``docs/logs.md``): one msgpack channel per Zenoh key of the run,
``/liveliness``, the Foxglove channels, and the metadata records named here.
"""

MAGIC = b"\x89MCAP0\r\n"
META_RUN = "formation.run"
META_SCENARIO = "formation.scenario"
META_RECORDING = "formation.recording"
META_BUILDS = "formation.builds"  # every process's build (version, commit, sources hash, host)
LIVELINESS_TOPIC = "/liveliness"
RAW_ENCODING = "msgpack"
LOG_FORMAT = "1"
