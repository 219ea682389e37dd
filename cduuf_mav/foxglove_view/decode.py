"""Reading the Foxglove channels back: protobuf messages of Foxglove's well-known schemas decoded
from the schema a channel carries (MCAP schema record, WebSocket advertisement). Needs the
``protobuf`` package (a test extra)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


def protobuf_decoder(schema_name: str, file_descriptor_set: bytes) -> Callable[[bytes], Any]:
    """A function bytes -> message for ``schema_name`` (e.g. ``foxglove.SceneUpdate``) from its
    serialized ``FileDescriptorSet``. Raises ValueError if the set does not define the type."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(bytes(file_descriptor_set))
    pool = descriptor_pool.DescriptorPool()
    pending = list(fds.file)
    added: set[str] = set()
    while pending:  # dependencies first, whatever the set's order
        ready = [f for f in pending if all(d in added for d in f.dependency)]
        if not ready:
            raise ValueError(f"{schema_name}: the schema's file descriptors depend on files it lacks")
        for f in ready:
            pool.Add(f)
            added.add(f.name)
            pending.remove(f)
    try:
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))
    except KeyError as exc:
        raise ValueError(f"the schema does not define {schema_name}") from exc
    return cls.FromString
