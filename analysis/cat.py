"""``formation log cat LOG``: every message of a run log as one JSON line, decoded, any channel
(docs/logs.md, "Log tools"). The line has ``mcap cat --json``'s fields, ``topic``, ``sequence``,
``log_time``, ``publish_time`` (seconds, exact to the nanosecond) and ``data``, and ``t``
(seconds of simulated time).

How ``data`` is decoded, by the channel's encoding:

* ``msgpack`` (the run's keys, ``/liveliness``): the map as it is; a ``bin`` field is this
  project's float64 array (little-endian, row-major: ``world/state``'s p, v, ...) and is printed
  as a flat list of numbers; a ``bin`` of another length as ``{"base64": ...}``;
* ``json`` (``/metrics``): the message itself;
* ``protobuf`` (``/scene/*``, ``/events``): decoded with the descriptors the file holds
  (protobuf, in the ``foxglove`` extra), as protobuf's JSON mapping; without protobuf, or for
  another encoding, ``{"base64": ...}``.

Numbers that JSON cannot hold (NaN, infinities) are printed as the strings "NaN", "Infinity",
"-Infinity".
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Iterator
from typing import Any

from formation.analysis.filter import TimeWindow, TopicSelection, time_origin_ns
from formation.analysis.logfile import LogError, open_log


def _seconds(ns: int) -> str:
    """A JSON number of seconds, exact to the nanosecond (as ``mcap cat`` prints its times)."""
    sign, ns = ("-", -ns) if ns < 0 else ("", ns)
    return f"{sign}{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def _plain(value: Any) -> Any:
    """A decoded msgpack value as JSON types: bins as float64 lists, non-finite floats named."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (bytes, bytearray)):
        if len(value) % 8 == 0:
            import numpy as np

            return [_plain(float(x)) for x in np.frombuffer(bytes(value), dtype="<f8")]
        return {"base64": base64.b64encode(value).decode()}
    if isinstance(value, float) and not math.isfinite(value):
        return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")
    return value


class Decoder:
    """Decodes messages by their channel's encoding and schema (a protobuf class per schema)."""

    def __init__(self) -> None:
        self.proto: dict[tuple[str, bytes], Any] = {}

    def decode(self, encoding: str, schema: Any, data: bytes) -> Any:
        if encoding == "msgpack":
            import msgpack

            try:
                return _plain(msgpack.unpackb(data, raw=False, strict_map_key=False))
            except (ValueError, msgpack.UnpackException):
                return {"base64": base64.b64encode(data).decode(), "error": "not msgpack"}
        if encoding == "json":
            try:
                return _plain(json.loads(data))
            except ValueError:
                return {"base64": base64.b64encode(data).decode(), "error": "not JSON"}
        if encoding == "protobuf" and schema is not None:
            cls = self._proto_class(schema)
            if cls is not None:
                from google.protobuf import json_format

                return json_format.MessageToDict(cls.FromString(data))
        return {"base64": base64.b64encode(data).decode(), "encoding": encoding}

    def _proto_class(self, schema: Any) -> Any:
        key = (schema.name, bytes(schema.data))
        if key not in self.proto:
            try:
                from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
            except ImportError:
                self.proto[key] = None
                return None
            fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
            pool = descriptor_pool.DescriptorPool()
            for fd in fds.file:
                pool.Add(fd)
            self.proto[key] = message_factory.GetMessageClass(
                pool.FindMessageTypeByName(schema.name)
            )
        return self.proto[key]


def cat_lines(path: str, topics: TopicSelection, window: TimeWindow) -> Iterator[str]:
    """The JSON lines of ``formation log cat``, in the log's order (a segmented log: its
    segments in turn). A selection that matches no topic is a :class:`LogError`."""
    from mcap.reader import make_reader

    log = open_log(path)
    keep = topics.matcher(log.prefix)
    if not any(keep(c.topic) for c in log.channels):
        raise LogError(
            f"{log.path}: the selection ({topics.describe()}) matches none of its "
            f"{len(log.channels)} topics"
        )
    origin = time_origin_ns(log)
    lo, hi = window.bounds_ns(origin)
    dec = Decoder()
    for p in log.paths:
        try:
            with open(p, "rb") as fh:
                for schema, channel, msg in make_reader(fh).iter_messages(log_time_order=False):
                    if msg.log_time < lo or (hi is not None and msg.log_time >= hi):
                        continue
                    if not keep(channel.topic):
                        continue
                    data = dec.decode(channel.message_encoding, schema, msg.data)
                    yield (
                        f'{{"topic":{json.dumps(channel.topic)},"sequence":{msg.sequence},'
                        f'"log_time":{_seconds(msg.log_time)},'
                        f'"publish_time":{_seconds(msg.publish_time)},'
                        f'"t":{_seconds(msg.log_time - origin)},'
                        f'"data":{json.dumps(data, sort_keys=True, allow_nan=False)}}}'
                    )
        except LogError:
            raise
        except Exception as exc:  # noqa: BLE001  (mcap and protobuf raise several types)
            raise LogError(
                f"{p}: damaged MCAP data ({type(exc).__name__}: {exc}); "
                f"try 'formation log recover {p}'"
            ) from None
