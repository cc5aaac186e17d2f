"""Ubi Interact message classes, built from the ``.proto`` files of ``@tum-far/ubii-msg-formats``.

The field numbers of Ubi's messages changed between versions of its message-format package,
so actnet speaks exactly one version: the one the master node ``@tum-far/ubii-nodejs-backend``
0.4.0 depends on, :data:`MSG_FORMATS_VERSION`. Its ``.proto`` files are compiled (``protoc
--include_imports --descriptor_set_out``) into ``ubii-msg-formats-<version>.binpb``, shipped
with actnet; the classes are made from that descriptor set at import. ``python -m
actnet.ubii.messages PROTO_ROOT`` recompiles it from the package's ``src`` folder (needs
``grpcio-tools``); a test checks that the shipped file equals a fresh compile of the
installed master's package and pins the field numbers actnet relies on.

Classes (made on first use): ``ServiceRequest``, ``ServiceReply``, ``TopicData`` (and, through their
fields, ``Client``, ``TopicSubscription``, ``TopicDataRecord``, ``FloatList``, ``Error``).
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

MSG_FORMATS_VERSION = "0.14.4"
DESCRIPTOR_SET = Path(__file__).with_name(f"ubii-msg-formats-{MSG_FORMATS_VERSION}.binpb")
ROOT_PROTOS = ("proto/services/serviceRequest.proto", "proto/services/serviceReply.proto", "proto/topicData/topicData.proto")

# Ubi's service topics (``DEFAULT_TOPICS.SERVICES`` of the message-format package).
SERVER_CONFIG = "/services/server_configuration"
CLIENT_REGISTRATION = "/services/client/registration"
CLIENT_DEREGISTRATION = "/services/client/deregistration"
TOPIC_SUBSCRIPTION = "/services/topic_subscription"


def load_descriptor_set(data: bytes | None = None) -> descriptor_pb2.FileDescriptorSet:
    """The shipped descriptor set (or one given as bytes), parsed."""
    fds = descriptor_pb2.FileDescriptorSet()
    fds.ParseFromString(DESCRIPTOR_SET.read_bytes() if data is None else data)
    return fds


@functools.cache
def _classes() -> dict:
    pool = descriptor_pool.DescriptorPool()
    fds = load_descriptor_set()
    for file in fds.file:
        pool.Add(file)
    return {name: message_factory.GetMessageClass(pool.FindMessageTypeByName(name)) for name in _NAMES.values()}


_NAMES = {"ServiceRequest": "ubii.services.ServiceRequest", "ServiceReply": "ubii.services.ServiceReply", "TopicData": "ubii.topicData.TopicData"}


def __getattr__(name: str):
    """``ServiceRequest``, ``ServiceReply``, ``TopicData``: made on first use."""
    if name in _NAMES:
        return _classes()[_NAMES[name]]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def compile_descriptor_set(proto_root: str | Path) -> bytes:
    """Compile the message-format package's protos under ``proto_root`` (its ``src`` folder,
    which holds ``proto/``) into a serialized ``FileDescriptorSet`` with all imports."""
    from grpc_tools import protoc

    root = Path(proto_root)
    missing = [p for p in ROOT_PROTOS if not (root / p).is_file()]
    if missing:
        raise FileNotFoundError(f"{root}: not a ubii-msg-formats src folder (missing {', '.join(missing)})")
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "set.binpb"
        rc = protoc.main(["protoc", f"-I{root}", "--include_imports", f"--descriptor_set_out={out}", *ROOT_PROTOS])
        if rc != 0:
            raise RuntimeError(f"protoc failed on {root} (exit {rc})")
        return out.read_bytes()


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python -m actnet.ubii.messages PROTO_ROOT  (the src folder of @tum-far/ubii-msg-formats)", file=sys.stderr)
        return 2
    from ..io import atomic_path

    data = compile_descriptor_set(argv[0])
    with atomic_path(DESCRIPTOR_SET) as tmp:
        Path(tmp).write_bytes(data)
    print(f"wrote {DESCRIPTOR_SET} ({len(data)} bytes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
