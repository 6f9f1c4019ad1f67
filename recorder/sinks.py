"""The recorder's sinks: where ``RecorderCore`` (``recorder/core.py``) writes, one of two.

* ``FoxgloveSink``: foxglove-sdk's MCAP writer (``foxglove.open_mcap``; Rust, about 1 us a
  message against the ``mcap`` library's 6) and, with ``--live``, its WebSocket server, both on
  one ``foxglove.Context``: the server sees the same channels but the raw ones (the run's keys,
  ``/liveliness``). Used when the file holds the Foxglove scene (foxglove-sdk installed) or the
  run is served live.
* ``McapSink``: the ``mcap`` library's ``Writer`` (a core dependency: no foxglove-sdk), for the
  raw channels, ``/liveliness`` and ``/metrics``.

Both write zstd chunks of ``CHUNK_BYTES`` (small, so a SIGKILLed recorder loses at most the last
one) and answer the same five calls: ``channel``, ``log``, ``metadata``, ``flush``, ``close``;
and two more for a log in segments (``recorder/segments.py``): ``reopen`` (close this file,
go on in another with the same channels) and ``bytes_written``.
"""

from __future__ import annotations

from pathlib import Path
from typing import IO, Any

from formation.contract.logformat import LIVELINESS_TOPIC
from formation.contract.version import build_info

CHUNK_BYTES = 32 * 1024


def foxglove_available() -> bool:
    """Whether foxglove-sdk is installed: the Foxglove scene channels and the live view need it;
    the raw channels, ``/liveliness`` and ``/metrics`` need only ``mcap`` (a core dependency)."""
    try:
        import foxglove  # noqa: F401
    except ImportError:
        return False
    return True


class McapSink:
    """The log file through the ``mcap`` library (a core install: no foxglove-sdk)."""

    def __init__(self, out: str | Path | IO[bytes], chunk_bytes: int) -> None:
        self._fh: IO[bytes]
        if isinstance(out, (str, Path)):  # a path: this sink opens the file and closes it
            self._owns, self._fh = True, open(out, "wb")  # noqa: SIM115
        else:
            self._owns, self._fh = False, out
        self._chunk_bytes = chunk_bytes
        self._specs: list[tuple[str, str, str, str, bytes]] = []  # every channel, in order
        self.writer = self._start()
        self.live = False

    def _start(self) -> Any:
        from mcap.writer import CompressionType, Writer

        writer = Writer(  # a data-section CRC, as foxglove-sdk's writer stores one
            self._fh,
            chunk_size=self._chunk_bytes,
            compression=CompressionType.ZSTD,
            enable_data_crcs=True,
        )
        writer.start(profile="", library=f"formation {build_info().version} (mcap)")
        return writer

    def channel(
        self,
        topic: str,
        message_encoding: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
    ) -> int:
        self._specs.append((topic, message_encoding, schema_name, schema_encoding, schema_data))
        return self._register(*self._specs[-1])

    def _register(
        self,
        topic: str,
        message_encoding: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
    ) -> int:
        sid = self.writer.register_schema(schema_name, schema_encoding, schema_data)
        return int(self.writer.register_channel(topic, message_encoding, sid))

    def reopen(self, out: Path, rename_to: Path | None = None) -> None:
        """Finish this file (then rename it ``rename_to``, if given) and go on in ``out`` with
        every channel registered again, in the same order: the same channel ids (the writer
        numbers them from 1)."""
        self.close()
        if rename_to is not None:
            Path(self._fh.name).rename(rename_to)
        self._owns, self._fh = True, open(out, "wb")  # noqa: SIM115
        self.writer = self._start()
        for spec in self._specs:
            self._register(*spec)

    def bytes_written(self) -> int:
        return int(self._fh.tell())

    def log(self, channel: int, data: bytes, log_ns: int) -> None:
        self.writer.add_message(channel, log_time=log_ns, data=data, publish_time=log_ns)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self.writer.add_metadata(name, data)

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.finish()
        if self._owns:
            self._fh.close()


class FoxgloveSink:
    """The log file through foxglove-sdk's writer (Rust: about 1 us a message against the mcap
    library's 6), and the live WebSocket view on the same channels (not the raw ones)."""

    def __init__(
        self,
        out: str | Path | IO[bytes] | None,
        live: tuple[str, int] | None,
        chunk_bytes: int,
        run_id: str,
    ) -> None:
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        self.fox = foxglove
        self.ctx = foxglove.Context()
        self.writer: Any = None
        self.server: Any = None
        self._opts = MCAPWriteOptions(
            chunk_size=chunk_bytes, compression=MCAPCompression.Zstd, compression_threads=0
        )
        self._path = out if isinstance(out, (str, Path)) else None
        if out is not None:
            self.writer = foxglove.open_mcap(out, context=self.ctx, writer_options=self._opts)
        if live is not None:
            self.server = foxglove.start_server(
                name=f"formation {run_id}",
                host=live[0],
                port=live[1],
                context=self.ctx,
                channel_filter=lambda ch: (
                    not (ch.topic.startswith("formation/") or ch.topic == LIVELINESS_TOPIC)
                ),
            )
        self.live = live is not None

    def channel(
        self,
        topic: str,
        message_encoding: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
    ) -> Any:
        schema = self.fox.Schema(name=schema_name, encoding=schema_encoding, data=schema_data)
        return self.fox.Channel(
            topic, message_encoding=message_encoding, context=self.ctx, schema=schema
        ).base

    def log(self, channel: Any, data: bytes, log_ns: int) -> None:
        channel.log(data, log_ns)  # BaseChannel.log(bytes, log_time): foxglove's wrapper skipped

    def metadata(self, name: str, data: dict[str, str]) -> None:
        if self.writer is not None:
            self.writer.write_metadata(name, data)

    def flush(self) -> None:
        if self.writer is not None:
            self.writer.flush()

    def reopen(self, out: Path, rename_to: Path | None = None) -> None:
        """Close this file (then rename it ``rename_to``, if given) and go on in ``out``: the
        channels live in the Context, and the writer writes each one again before its first
        message there."""
        if self.writer is not None:
            self.writer.close()
        if rename_to is not None and self._path is not None:
            Path(self._path).rename(rename_to)
        self._path = out
        self.writer = self.fox.open_mcap(out, context=self.ctx, writer_options=self._opts)

    def bytes_written(self) -> int:
        import os

        return os.stat(self._path).st_size if self._path is not None else 0

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        if self.server is not None:
            self.server.stop()
            self.server = None


Sink = McapSink | FoxgloveSink


def open_sink(
    out: str | Path | IO[bytes] | None,
    live: tuple[str, int] | None,
    chunk_bytes: int,
    run_id: str,
    with_scene: bool,
) -> Sink | None:
    """foxglove-sdk's sink with the scene (or the live view), else the ``mcap`` library's for a
    file, else none (no file, no live view)."""
    if with_scene:
        return FoxgloveSink(out, live, chunk_bytes, run_id)
    if out is not None:
        return McapSink(out, chunk_bytes)
    return None
