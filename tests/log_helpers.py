"""Helpers of the recording / replay / report tests (tests/test_recording.py,
tests/test_replay_report.py): a check that no tagged process at all is left (the recorder
included), and a reader for the Foxglove scene channels that decodes them from the protobuf
descriptors stored in the file itself; and an editor of run logs (``edit_log``) for the tests of
``formation replay --verify`` (tests/test_verify.py).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest

from tests.helpers import all_processes, has_tag, no_orphans, reap_leftovers  # noqa: F401


@pytest.fixture(autouse=True)
def nothing_left(no_orphans: str) -> Iterator[None]:  # noqa: F811
    """After the test, no process carrying the test's tag (helpers.no_orphans sets it) is alive:
    any process, not only the roles helpers knows (the recorder is ``-m formation.recorder``)."""
    yield
    me = os.getpid()
    end = time.monotonic() + 5.0
    while True:
        left = [
            p
            for p in all_processes()
            if p.pid != me and p.state != "Z" and has_tag(p.pid, no_orphans)
        ]
        if not left or time.monotonic() >= end:
            break
        time.sleep(0.05)
    if left:
        reap_leftovers(left)
        pytest.fail("processes left behind:\n  " + "\n  ".join(map(str, left)))


def scene_messages(path: Path, topic: str) -> list[tuple[int, Any]]:
    """(log_time, decoded message) of a protobuf channel, decoded with google.protobuf from the
    FileDescriptorSet the file holds (nothing from foxglove-sdk)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader

    out = []
    classes: dict[int, Any] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages(topics=[topic]):
            assert channel.message_encoding == "protobuf"
            assert schema is not None and schema.encoding == "protobuf"
            cls = classes.get(schema.id)
            if cls is None:
                fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
                pool = descriptor_pool.DescriptorPool()
                for fd in fds.file:
                    pool.Add(fd)
                cls = classes[schema.id] = message_factory.GetMessageClass(
                    pool.FindMessageTypeByName(schema.name)
                )
            out.append((message.log_time, cls.FromString(message.data)))
    return out


# --------------------------------------------------------------------------------------------
# Editing a run log (tests/test_verify.py): read it with the mcap library, write a new file with
# the change, everything else as it was.
# --------------------------------------------------------------------------------------------

Change = Callable[[str, int, bytes], "bytes | None"]


def edit_log(
    src: Path,
    dst: Path,
    change: Change,
    fix_counts: bool = True,
    metadata_change: Callable[[str, dict[str, str]], dict[str, str]] | None = None,
) -> dict[str, int]:
    """Copy the MCAP file ``src`` to ``dst`` message by message, passing every message of the
    run through ``change(rel, nth, payload)``: ``rel`` is its key after the run prefix, ``nth``
    its index among that key's messages (from 0); it returns the payload to write (the same or
    another) or None to leave the message out. Schemas, channels, times, sequence numbers and
    metadata are copied; with ``fix_counts`` the recorder's counts per key (metadata
    ``formation.recording``) are made to match the new file, as a careful forger would;
    ``metadata_change(name, record)`` gives each metadata record as it is to be written.
    Returns how many messages were changed and left out."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(src, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        prefix = dict(metadata)["formation.run"]["prefix"] + "/"
        records = [
            (ch.id, msg.log_time, msg.publish_time, msg.sequence, msg.data)
            for _s, ch, msg in reader.iter_messages(log_time_order=False)
        ]
    done = {"changed": 0, "dropped": 0}
    counts: dict[str, int] = {}
    nth: dict[str, int] = {}
    with open(dst, "wb") as out:
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start(profile="", library="tests/log_helpers.edit_log")
        schema_ids = {
            sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()
        }
        channel_ids = {
            cid: w.register_channel(
                c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), dict(c.metadata)
            )
            for cid, c in summary.channels.items()
        }
        for cid, log_time, publish_time, sequence, data in records:
            topic = summary.channels[cid].topic
            if topic.startswith(prefix):
                rel = topic[len(prefix) :]
                index = nth[rel] = nth.get(rel, -1) + 1
                new = change(rel, index, data)
                if new is None:
                    done["dropped"] += 1
                    continue
                if new != data:
                    done["changed"] += 1
                data = new
                counts[rel] = counts.get(rel, 0) + 1
            w.add_message(channel_ids[cid], log_time, data, publish_time, sequence)
        for name, meta in metadata:
            if name == "formation.recording" and fix_counts:
                rec = json.loads(meta["json"])
                rec["received_by_key"] = dict(sorted(counts.items()))
                rec["messages_recorded"] = rec["messages_sent"] = sum(counts.values())
                meta = {**meta, "json": json.dumps(rec, sort_keys=True)}
            if metadata_change is not None:
                meta = metadata_change(name, meta)
            w.add_metadata(name, meta)
        w.finish()
    return done


def unpack(payload: bytes) -> dict[str, Any]:
    return msgpack.unpackb(payload, raw=False, strict_map_key=False)


def pack(obj: dict[str, Any]) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)
