"""Helpers of the recording / replay / report tests (tests/test_recording.py,
tests/test_replay_report.py): a check that no tagged process at all is left (the recorder
included), and a reader for the Foxglove scene channels that decodes them from the protobuf
descriptors stored in the file itself.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.helpers import all_processes, has_tag, no_orphans, reap_leftovers  # noqa: F401


@pytest.fixture(autouse=True)
def nothing_left(no_orphans: str) -> Iterator[None]:  # noqa: F811
    """After the test, no process carrying the test's tag (helpers.no_orphans sets it) is alive:
    any process, not only the roles helpers knows (the recorder is ``-m recorder``)."""
    yield
    me = os.getpid()
    end = time.monotonic() + 5.0
    while True:
        left = [p for p in all_processes() if p.pid != me and p.state != "Z" and has_tag(p.pid, no_orphans)]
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
                cls = classes[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            out.append((message.log_time, cls.FromString(message.data)))
    return out
