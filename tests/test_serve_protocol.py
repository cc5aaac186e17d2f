"""The wire protocol: golden vectors (bytes on disk, shared with web/test/protocol.test.ts)
pin the format of both versions; encode and decode agree with them; malformed bytes give the
right codes.

Regenerate the vectors (only on a deliberate format change, with a version bump):
``ACTNET_REGEN_PROTOCOL=1 python -m pytest tests/test_serve_protocol.py``."""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np
import pytest

from actnet.serve import protocol as P

DATA = Path(__file__).parent / "data" / "protocol"

FEATURES = [(i - 48) / 64 for i in range(96)]  # exact in float32
VELOCITIES = [((i * 37) % 97 - 48) / 32 for i in range(96)]
HELLO = {"protocol": 1, "bundle": "8649c5a0", "features": "rotvec", "frame": "unity", "token": "s3cret"}
WELCOME = {"protocol": 1, "bundle": {"name": "bundle", "sha256": "ab" * 32}, "features": {"name": "rotvec"}, "frame": "world",
           "bones": ["Hips", "Spine"], "dt": 0.02, "seq_length": 5, "num_features": 12, "num_outputs": 12}  # fmt: skip
# Version 2: the body and the layouts (a jointed policy's, cut to a few columns).
OBSERVATION = [(i - 6) / 8 for i in range(12)]
ACTION = [((i * 5) % 7 - 3) / 4 for i in range(4)]
HELLO_V2 = {"protocol": 2, "bundle": "squat_policy", "body": {"kind": "jointed", "root": "Hips"}, "observation": ["root.height", "root.up.x"],
            "action": ["offset.Spine.x", "offset.Spine.y", "offset.Spine.z", "offset.LeftUpLeg.x"], "token": "s3cret"}  # fmt: skip
WELCOME_V2 = {"protocol": 2, "bundle": {"name": "squat_policy", "sha256": "cd" * 32, "kind": "mlp", "format": "actnet-policy"}, "features": None,
              "frame": "world", "bones": ["Hips", "Spine"], "dt": 0.02, "seq_length": 1, "num_features": 12, "num_outputs": 4,
              "body": {"kind": "jointed", "root": "Hips", "joints": {"Spine": "ball"}, "control_dt": 0.02, "physics_dt": 0.005},
              "observation": {"name": "observation", "dtype": "float32", "shape": [12], "columns": [f"c{i}" for i in range(12)]},
              "action": {"name": "action", "dtype": "float32", "shape": [4], "columns": [f"a{i}" for i in range(4)], "kind": "pd", "scale_rad": 0.5}}  # fmt: skip


def _good() -> dict[str, tuple[bytes, list[dict], int]]:
    """name -> (bytes, expected decoded frames, protocol version)."""
    v1 = {
        "hello": (P.encode_hello(HELLO, 1), [{"type": "HELLO", "json": HELLO}]),
        "welcome": (P.encode_welcome(WELCOME, 1), [{"type": "WELCOME", "json": WELCOME}]),
        "state": (P.encode_state(7, 123456, FEATURES, 1), [{"type": "STATE", "session": 7, "step": 123456, "values": FEATURES}]),
        "action": (P.encode_action(7, 123456, VELOCITIES, 1), [{"type": "ACTION", "session": 7, "step": 123456, "values": VELOCITIES}]),
        "error": (P.encode_error(3, 9, P.ErrorCode.NON_FINITE, "NaN or Inf in the features", 1),
                  [{"type": "ERROR", "session": 3, "step": 9, "code": 6, "message": "NaN or Inf in the features"}]),
        "error_connection": (P.encode_error(P.NO_SESSION, 0, P.ErrorCode.UNAUTHORIZED, "token wrong", 1),
                             [{"type": "ERROR", "session": 4294967295, "step": 0, "code": 10, "message": "token wrong"}]),
        "reset": (P.encode_reset(42, 1), [{"type": "RESET", "session": 42}]),
        "multi_state": (P.encode_states([(0, 1, FEATURES), (4294967294, 4294967295, FEATURES[::-1])], 1),
                        [{"type": "STATE", "session": 0, "step": 1, "values": FEATURES},
                         {"type": "STATE", "session": 4294967294, "step": 4294967295, "values": FEATURES[::-1]}]),
    }  # fmt: skip
    v2 = {
        "hello_v2": (P.encode_hello(HELLO_V2, 2), [{"type": "HELLO", "json": HELLO_V2}]),
        "welcome_v2": (P.encode_welcome(WELCOME_V2, 2), [{"type": "WELCOME", "json": WELCOME_V2}]),
        "state_v2": (P.encode_state(3, 77, OBSERVATION, 2), [{"type": "STATE", "session": 3, "step": 77, "values": OBSERVATION}]),
        "action_v2": (P.encode_action(3, 77, ACTION, 2), [{"type": "ACTION", "session": 3, "step": 77, "values": ACTION}]),
        "error_layout_v2": (P.encode_error(P.NO_SESSION, 0, P.ErrorCode.LAYOUT_MISMATCH, "this server drives the jointed body, not 'free'", 2),
                            [{"type": "ERROR", "session": 4294967295, "step": 0, "code": 20, "message": "this server drives the jointed body, not 'free'"}]),
        "reset_v2": (P.encode_reset(3, 2), [{"type": "RESET", "session": 3}]),
    }  # fmt: skip
    return {name: (*entry, 1) for name, entry in v1.items()} | {name: (*entry, 2) for name, entry in v2.items()}


def _bad() -> dict[str, tuple[bytes, int]]:
    state = P.encode_state(1, 2, FEATURES[:6], 1)
    return {
        "bad_magic": (b"ACTX" + state[4:], P.ErrorCode.BAD_MAGIC),
        "bad_version": (state[:4] + b"\x03" + state[5:], P.ErrorCode.BAD_VERSION),
        "version_zero": (state[:4] + b"\x00" + state[5:], P.ErrorCode.BAD_VERSION),
        "truncated_header": (state[:7], P.ErrorCode.TRUNCATED),
        "truncated_payload": (state[:-1], P.ErrorCode.TRUNCATED),
        "nonzero_flags": (state[:6] + b"\x01\x00" + state[8:], P.ErrorCode.TRUNCATED),
        "unknown_type": (P.header(99, 0, 1), P.ErrorCode.UNKNOWN_TYPE),
    }


def _write_vectors() -> None:
    DATA.mkdir(parents=True, exist_ok=True)
    manifest = {"version": P.VERSION, "versions": list(P.VERSIONS), "header_size": P.HEADER_SIZE, "types": {t.name: int(t) for t in P.FrameType},
                "error_codes": {c.name: int(c) for c in P.ErrorCode}, "good": {}, "bad": {}}  # fmt: skip
    for name, (data, frames, version) in _good().items():
        (DATA / f"{name}.bin").write_bytes(data)
        manifest["good"][name] = {"file": f"{name}.bin", "version": version, "size": len(data), "frames": frames}
    for name, (data, code) in _bad().items():
        (DATA / f"{name}.bin").write_bytes(data)
        manifest["bad"][name] = {"file": f"{name}.bin", "code": int(code), "name": P.ErrorCode(code).name}
    (DATA / "vectors.json").write_text(json.dumps(manifest, indent=1) + "\n")


if os.environ.get("ACTNET_REGEN_PROTOCOL") == "1":  # pragma: no cover
    _write_vectors()

MANIFEST = json.loads((DATA / "vectors.json").read_text())


def _as_dict(item) -> dict:
    if isinstance(item, P.Hello):
        return {"type": P.FrameType(item.type).name, "json": item.data}
    if isinstance(item, P.State):
        return {"type": "STATE", "session": item.session, "step": item.step, "values": item.features.tolist()}
    if isinstance(item, P.Action):
        return {"type": "ACTION", "session": item.session, "step": item.step, "values": item.velocities.tolist()}
    if isinstance(item, P.Error):
        return {"type": "ERROR", "session": item.session, "step": item.step, "code": item.code, "message": item.message}
    return {"type": "RESET", "session": item[1]}


@pytest.mark.parametrize("name", sorted(_good()))
def test_encoding_matches_golden_bytes(name):
    data, frames, version = _good()[name]
    assert (DATA / f"{name}.bin").read_bytes() == data, f"{name}: the encoder changed the wire format"
    assert MANIFEST["good"][name]["frames"] == frames and MANIFEST["good"][name]["version"] == version


@pytest.mark.parametrize("name", sorted(MANIFEST["good"]))
def test_golden_bytes_decode(name):
    entry = MANIFEST["good"][name]
    data = (DATA / entry["file"]).read_bytes()
    assert len(data) == entry["size"]
    assert [_as_dict(x) for x in P.decode_message(data)] == entry["frames"]
    assert {f.version for f in P.split_frames(data)} == {entry["version"]} and data[4] == entry["version"]


@pytest.mark.parametrize("name", sorted(MANIFEST["bad"]))
def test_bad_vectors_give_their_codes(name):
    entry = MANIFEST["bad"][name]
    with pytest.raises(P.ProtocolError) as info:
        P.decode_message((DATA / entry["file"]).read_bytes())
    assert info.value.code == entry["code"] and info.value.code.fatal


def test_manifest_lists_every_type_and_code():
    assert MANIFEST["types"] == {t.name: int(t) for t in P.FrameType}
    assert MANIFEST["error_codes"] == {c.name: int(c) for c in P.ErrorCode}
    assert MANIFEST["version"] == P.VERSION == 2 and MANIFEST["versions"] == list(P.VERSIONS) == [1, 2]


def test_header_layout_field_by_field():
    data = (DATA / "state.bin").read_bytes()
    assert data[:4] == b"ACTN" and data[4] == 1 and data[5] == 3 and data[6:8] == b"\0\0"
    assert struct.unpack_from("<I", data, 8)[0] == len(data) - 12 == 8 + 4 * 96
    assert struct.unpack_from("<II", data, 12) == (7, 123456)
    np.testing.assert_array_equal(np.frombuffer(data, "<f4", offset=20), np.float32(FEATURES))


def test_vector_length_checks():
    payload = P.encode_state(5, 6, FEATURES[:10])[P.HEADER_SIZE :]
    with pytest.raises(P.ProtocolError) as info:
        P.decode_vector(payload, 96)
    assert info.value.code == P.ErrorCode.BAD_LENGTH and (info.value.session, info.value.step) == (5, 6)
    with pytest.raises(P.ProtocolError) as info:
        P.decode_vector(b"\0" * 5)
    assert info.value.code == P.ErrorCode.BAD_LENGTH
    with pytest.raises(P.ProtocolError):
        P.decode_message("text")
    with pytest.raises(P.ProtocolError):
        P.decode_message(b"")


def test_random_bytes_never_raise_anything_but_protocol_errors():
    rng = np.random.default_rng(0)
    good = [d for d, _, _ in _good().values()]
    for i in range(3000):
        base = bytearray(good[i % len(good)])
        kind = i % 3
        if kind == 0:
            data = bytes(rng.integers(0, 256, int(rng.integers(0, 64)), dtype=np.uint8))
        elif kind == 1:
            for _ in range(int(rng.integers(1, 4))):
                base[int(rng.integers(0, len(base)))] = int(rng.integers(0, 256))
            data = bytes(base)
        else:
            data = bytes(base[: int(rng.integers(0, len(base)))])
        try:
            P.decode_message(data)
        except P.ProtocolError:
            pass
