"""The bus codec: every payload round-trips, every bad payload is a DecodeError with a reason, arrays
and tensors keep their exact bits, and the committed generated code matches proto/."""

from __future__ import annotations

import pickle
import shutil
import struct
import subprocess
import sys
import zlib
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from google.protobuf.message import Message

from services.common import codec, protogen
from services.common.codec import (
    MESSAGES,
    SCHEMA_VERSION,
    DecodeError,
    ValidationError,
    decode,
    decode_any,
    encode,
    encoding_of,
)
from services.common.pb.dreus.v1 import chaos_pb2, db_pb2, fl_pb2, perception_pb2, world_pb2

REPO = Path(__file__).resolve().parents[1]
JPEG = b"\xff\xd8\xff\xe0" + bytes(range(40))  # only the start-of-image marker is checked
# a face crop as the face stage sends it: an 8x8 BGR PNG (its kind, size and checksums are checked)
CROP_PIXELS = np.arange(8 * 8 * 3, dtype=np.uint8).reshape(8, 8, 3)
PNG = cv2.imencode(".png", CROP_PIXELS)[1].tobytes()
# top-level messages that travel only inside payloads
PARTS = {"dreus.v1.Tensor", "dreus.v1.KnownSurvivor", "dreus.v1.Described"}


def _tensor(name: str = "w", shape: tuple[int, ...] = (2, 3)) -> fl_pb2.Tensor:
    return codec.tensors_to_msgs({name: torch.arange(float(np.prod(shape))).reshape(shape)})[0]


def _frame() -> world_pb2.CameraFrame:
    return world_pb2.CameraFrame(schema=1, tick=9, uav_id=4, jpeg=JPEG, x=1.5, y=2.5, z=3.0, width=64, height=48,
                                 cell_m=2.0, time_s=90.0, view_cells=3.0)


def _last(msg: Message) -> Message:
    msg.last = True
    return msg


# One fully populated, valid message of every payload type (every field set to a non-default value).
SAMPLES: dict[str, Callable[[], Message]] = {
    "dreus.v1.Tick": lambda: world_pb2.Tick(
        schema=1, mission="m1", tick=2**40 + 7, episode=3, world_time_s=12.5, deadline_ms=250, mission_over=True,
        debris=[1, 2, 1, 5, 6, 2]),
    "dreus.v1.Observation": lambda: _last(codec.obs_to_msg(9, 2, 4, np.linspace(-1, 1, 27, dtype=np.float32))),
    "dreus.v1.Action": lambda: world_pb2.Action(schema=1, tick=9, uav_id=4, action=10),
    "dreus.v1.UavState": lambda: world_pb2.UavState(
        schema=1, tick=9, episode=2, uav_id=4, x=-1, y=5, z=3, collisions=2, reward=-0.5,
        status=world_pb2.UavState.HOVERING, encounter=True),
    "dreus.v1.CameraFrame": lambda: _frame(),
    "dreus.v1.CameraTruth": lambda: world_pb2.CameraTruth(
        schema=1, tick=9, uav_id=4, survivor_ids=[3, 8], boxes=[1, 2, 10, 20, 5, 5, 9, 9], face=[True, False]),
    "dreus.v1.PersonBoxes": lambda: perception_pb2.PersonBoxes(
        schema=1, tick=9, uav_id=4, persons=[
            perception_pb2.PersonBoxes.Person(track_id=7, x0=1, y0=2, x1=10, y1=20, confidence=0.9,
                                              keypoints=[1.0, 2.0, 0.5] * 17)]),
    "dreus.v1.FaceCrops": lambda: perception_pb2.FaceCrops(
        schema=1, tick=9, uav_id=4, faces=[
            perception_pb2.FaceCrops.Face(track_id=7, image=PNG, format=perception_pb2.FaceCrops.Face.PNG,
                                          x0=1, y0=2, x1=5, y1=6, ground_x=3.25, ground_y=8.75, crop_x0=0.5,
                                          crop_y0=1.5, encode=True, confidence=0.75, pad_grey=117.5)]),
    "dreus.v1.PerceptionJob": lambda: perception_pb2.PerceptionJob(
        schema=1, job_id=12, stage="face", frame=_frame(), persons=SAMPLES["dreus.v1.PersonBoxes"](),
        faces=SAMPLES["dreus.v1.FaceCrops"]()),
    "dreus.v1.PerceptionResult": lambda: perception_pb2.PerceptionResult(
        schema=1, job_id=12, stage="describe", replica=2, persons=SAMPLES["dreus.v1.PersonBoxes"](),
        faces=SAMPLES["dreus.v1.FaceCrops"](), described=[perception_pb2.Described(
            track_id=7, emotion_scores=[0.1, 0.0, 0.2, 0.3, 0.2, 0.1, 0.1], encoding=[i / 128 for i in range(128)])],
        busy_ms=3.5, error="corrupt"),
    "dreus.v1.LinkRules": lambda: chaos_pb2.LinkRules(schema=1, version=3, rules=[chaos_pb2.LinkRules.Rule(
        role="uav", pattern="dreus/m1/uav/**", drop=0.3, delay_ms=200, jitter_ms=100, stall=True, cut=True,
        keep_order=True)]),
    "dreus.v1.WorkerReady": lambda: perception_pb2.WorkerReady(schema=1, stage="detect", replica=1, credits=2),
    "dreus.v1.PerceptionStats": lambda: perception_pb2.PerceptionStats(
        schema=1, frames_in=10, sightings=4, bad_frames=1, bad_face_crops=2,
        stages=[perception_pb2.PerceptionStats.Stage(
            stage="detect", depth=3, replicas=1, in_flight=2, done=8, dropped=1, failed=1, requeued=1,
            wait_p50_ms=1.5, wait_p99_ms=9.0, busy_p50_ms=60.0, busy_p99_ms=90.0)]),
    "dreus.v1.Sighting": lambda: db_pb2.Sighting(
        schema=1, write_id="w-1", uav_id=4, tick=9, time_s=4.5, x=3.25, y=8.75, confidence=0.8,
        emotion_scores=[0.1, 0.0, 0.2, 0.3, 0.2, 0.1, 0.1], encoding=[i / 128 for i in range(128)],
        track_id=7, face_jpeg=b"\xff\xd8\xff\xe0 a face's JPEG bytes \xff\xd9"),
    "dreus.v1.CoveredCells": lambda: db_pb2.CoveredCells(
        schema=1, write_id="c-1", uav_id=4, tick=9, episode=2, cells=[0, 13, 143, 2**20]),
    "dreus.v1.DamageAssessment": lambda: db_pb2.DamageAssessment(
        schema=1, write_id="d-1", building_id=5, severity=db_pb2.DamageAssessment.SEVERE, uav_id=4, tick=9,
        x=3, y=11),
    "dreus.v1.Ack": lambda: db_pb2.Ack(schema=1, write_ids=["w-1", "c-1", "d-1"]),
    "dreus.v1.RewardMap": lambda: db_pb2.RewardMap(
        schema=1, mission="m1", episode=2, tick=9, size_x=3, size_y=2,
        rewards=np.arange(6, dtype="<f4").tobytes(), covered=4),
    "dreus.v1.KnownSurvivors": lambda: db_pb2.KnownSurvivors(schema=1, mission="m1", survivors=[
        db_pb2.KnownSurvivor(id=3, x=1.5, y=2.5, last_seen_s=7.0, priority=0.7, emotion="fear", status="alerted")]),
    "dreus.v1.LocalModel": lambda: fl_pb2.LocalModel(
        schema=1, round=3, uav_id=4, experience=1200.0, tensors=[_tensor("w"), _tensor("b", (3,))]),
    "dreus.v1.GlobalModel": lambda: fl_pb2.GlobalModel(
        schema=1, round=3, aggregator="fedavg", tensors=[_tensor("w"), _tensor("b", (3,))]),
}


# --------------------------------------------------------------------------- schemas


def test_every_payload_is_registered_with_schema_as_field_one() -> None:
    assert set(MESSAGES) == set(SAMPLES)
    for module in (world_pb2, perception_pb2, db_pb2, fl_pb2, chaos_pb2):
        for desc in module.DESCRIPTOR.message_types_by_name.values():
            if desc.full_name in PARTS:
                assert "schema" not in desc.fields_by_name
                continue
            assert desc.full_name in MESSAGES, f"{desc.full_name} has no schema field"
            first = desc.fields[0]
            assert (first.name, first.number, first.type) == ("schema", 1, first.TYPE_UINT32), desc.full_name
    assert SCHEMA_VERSION == 1


def test_encoding_names_the_message_type() -> None:
    assert encoding_of(world_pb2.Tick) == "application/protobuf;dreus.v1.Tick"
    assert encoding_of(db_pb2.Sighting()) == "application/protobuf;dreus.v1.Sighting"
    with pytest.raises(TypeError):
        encoding_of(fl_pb2.Tensor)


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_round_trip(name: str) -> None:
    msg = SAMPLES[name]()
    cls = MESSAGES[name]
    assert len(msg.ListFields()) == len(msg.DESCRIPTOR.fields), "sample leaves a field at its default"
    back = decode(encode(msg), cls, encoding_of(cls))
    assert type(back) is cls and back == msg
    assert pickle.loads(pickle.dumps(back)) == msg  # classes live where their __module__ says


def test_encode_stamps_the_schema_version() -> None:
    msg = world_pb2.Action(tick=1, uav_id=2, action=3)
    assert msg.schema == 0
    back = decode(encode(msg), world_pb2.Action)
    assert msg.schema == back.schema == SCHEMA_VERSION


def test_encode_refuses_non_payloads_and_invalid_messages() -> None:
    with pytest.raises(TypeError):
        encode(_tensor())
    with pytest.raises(ValidationError, match="action 11"):
        encode(world_pb2.Action(action=11))
    assert encode(world_pb2.Action(action=11), check=False)


def test_decode_accepts_buffers_bare_encoding_and_encoding_objects() -> None:
    class ZenohLikeEncoding:
        def __str__(self) -> str:
            return "application/protobuf;dreus.v1.Ack"

    raw = encode(SAMPLES["dreus.v1.Ack"]())
    for payload in (raw, bytearray(raw), memoryview(raw)):
        assert decode(payload, db_pb2.Ack, "application/protobuf").write_ids == ["w-1", "c-1", "d-1"]
    assert decode(raw, db_pb2.Ack, ZenohLikeEncoding()).write_ids[0] == "w-1"  # type: ignore[arg-type]
    assert decode_any(raw, encoding_of(db_pb2.Ack)) == SAMPLES["dreus.v1.Ack"]()


# --------------------------------------------------------------------------- bad payloads


def _error(payload: bytes, cls: type[Message], encoding: str | None = None) -> DecodeError:
    with pytest.raises(DecodeError) as info:
        decode(payload, cls, encoding)
    assert info.value.kind in codec.DECODE_ERROR_KINDS and info.value.reason == str(info.value)
    assert info.value.reason
    return info.value


def test_garbage_bytes_do_not_parse() -> None:
    err = _error(b"\xff\xff\xff\xff\xff\xff", world_pb2.Tick)
    assert err.kind == "parse" and "dreus.v1.Tick" in err.reason


def test_truncated_payload_does_not_parse() -> None:
    raw = encode(SAMPLES["dreus.v1.LocalModel"]())
    err = _error(raw[: len(raw) - 5], fl_pb2.LocalModel)
    assert err.kind == "parse"


def test_wrong_encoding_is_refused() -> None:
    raw = encode(SAMPLES["dreus.v1.Tick"]())
    err = _error(raw, world_pb2.Action, encoding_of(world_pb2.Tick))
    assert err.kind == "encoding" and "dreus.v1.Tick" in err.reason and "dreus.v1.Action" in err.reason
    assert _error(raw, world_pb2.Tick, "zenoh/bytes").kind == "encoding"
    assert _error(raw, world_pb2.Tick, "text/plain").kind == "encoding"
    with pytest.raises(DecodeError, match="no known message"):
        decode_any(raw, "application/protobuf;dreus.v1.Nope")


@pytest.mark.parametrize(("schema", "words"), [(0, "missing"), (99, "newer")])
def test_schema_version_missing_or_newer(schema: int, words: str) -> None:
    msg = SAMPLES["dreus.v1.Tick"]()
    msg.schema = schema
    err = _error(msg.SerializeToString(), world_pb2.Tick, encoding_of(world_pb2.Tick))
    assert err.kind == "schema" and words in err.reason


def test_empty_payload_is_schema_missing() -> None:
    assert _error(b"", world_pb2.Action).kind == "schema"


def test_fuzzed_payloads_raise_only_decode_error() -> None:
    """Random bytes, truncations and bit flips of real payloads: a valid message or a DecodeError."""
    rng = np.random.default_rng(0)
    for name, make in SAMPLES.items():
        raw = encode(make())
        cls = MESSAGES[name]
        cases = [rng.bytes(int(rng.integers(1, 64))) for _ in range(20)]
        cases += [raw[:cut] for cut in rng.integers(0, len(raw), 20)]
        for _ in range(20):
            flipped = bytearray(raw)
            flipped[int(rng.integers(len(raw)))] ^= 1 << int(rng.integers(8))
            cases.append(bytes(flipped))
        for payload in cases:
            try:
                msg = decode(payload, cls)
            except DecodeError:
                continue
            assert codec.problem(msg) is None and 1 <= msg.schema <= SCHEMA_VERSION


def _with(name: str, **changes: object) -> Callable[[], Message]:
    def make() -> Message:
        msg = SAMPLES[name]()
        for field, value in changes.items():
            if isinstance(value, list):
                msg.ClearField(field)
                getattr(msg, field).extend(value)
            else:
                setattr(msg, field, value)
        return msg

    return make


def _bad_tensor(**changes: object) -> Callable[[], Message]:
    def make() -> Message:
        msg = SAMPLES["dreus.v1.LocalModel"]()
        for field, value in changes.items():
            if isinstance(value, list):
                msg.tensors[0].ClearField(field)
                getattr(msg.tensors[0], field).extend(value)
            else:
                setattr(msg.tensors[0], field, value)
        return msg

    return make


def _duplicate_tensor() -> Message:
    msg = SAMPLES["dreus.v1.GlobalModel"]()
    msg.tensors.append(_tensor("w"))
    return msg


def _bad_person(**changes: object) -> Callable[[], Message]:
    def make() -> Message:
        msg = SAMPLES["dreus.v1.PersonBoxes"]()
        person = msg.persons[0]
        for field, value in changes.items():
            if isinstance(value, list):
                del person.keypoints[:]
                person.keypoints.extend(value)
            else:
                setattr(person, field, value)
        return msg

    return make


def _bad_face(**changes: object) -> Callable[[], Message]:
    def make() -> Message:
        msg = SAMPLES["dreus.v1.FaceCrops"]()
        for field, value in changes.items():
            setattr(msg.faces[0], field, value)
        return msg

    return make


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _png(width: int = 8, height: int = 8, depth: int = 8, colour: int = 2, idat: bytes | None = None) -> bytes:
    """A PNG with well-formed, checksummed chunks around any header and data (what a forger can write)."""
    if idat is None:
        idat = zlib.compress(bytes((width * 3 + 1) * height))
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0))
            + _chunk(b"IDAT", idat) + _chunk(b"IEND", b""))


def _flipped(data: bytes, at: int) -> bytes:
    out = bytearray(data)
    out[at] ^= 0x10
    return bytes(out)


INVALID = {
    "crop format": (_bad_face(format=0), "format 0 is not PNG"),
    "crop is a jpeg": (_bad_face(image=JPEG), "not a PNG image"),
    "crop empty": (_bad_face(image=b""), "not a PNG image"),
    "crop bit flip": (_bad_face(image=_flipped(PNG, len(PNG) // 2)), "fails its checksum"),
    "crop truncated": (_bad_face(image=PNG[:-5]), "cut short"),
    "crop header only": (_bad_face(image=PNG[:33]), "no IEND"),
    "crop trailing bytes": (_bad_face(image=PNG + b"\0"), "1 bytes after"),
    "crop grey": (_bad_face(image=cv2.imencode(".png", CROP_PIXELS[:, :, 0])[1].tobytes()), "colour type 0"),
    "crop with alpha": (_bad_face(image=cv2.imencode(".png", np.zeros((8, 8, 4), np.uint8))[1].tobytes()),
                        "colour type 6"),
    "crop 16-bit": (_bad_face(image=cv2.imencode(".png", CROP_PIXELS.astype(np.uint16))[1].tobytes()),
                    "bit depth 16"),
    "crop huge": (_bad_face(image=_png(9000, 9000, idat=b"x")), "9000x9000 px"),
    "crop no side": (_bad_face(image=_png(0, 8)), "0x8 px"),
    "crop no data": (_bad_face(image=_png(idat=b"")[:-12 - 12] + _chunk(b"IEND", b"")), "without image data"),
    "crop no header": (_bad_face(image=b"\x89PNG\r\n\x1a\n" + _chunk(b"IEND", b"")), "without IHDR first"),
    "crop face outside": (_bad_face(x1=9.0), "is not inside its 8x8 crop"),
    "crop corner": (_bad_face(crop_x0=float("nan")), "crop corner"),
    "crop pad": (_bad_face(pad_grey=300.0), "pad_grey 300.0"),
    "describe job crop": (lambda: perception_pb2.PerceptionJob(schema=1, job_id=1, stage="describe",
                                                               faces=_bad_face(image=PNG[:-1])()), "cut short"),
    "obs length": (_with("dreus.v1.Observation", dim=28), "bytes for dim 28"),
    "obs dim 0": (_with("dreus.v1.Observation", dim=0, values=b""), "dim is 0"),
    "action range": (_with("dreus.v1.Action", action=11), "action 11 out of range"),
    "tick mission": (_with("dreus.v1.Tick", mission=""), "mission is empty"),
    "tick debris": (_with("dreus.v1.Tick", debris=[1, 2]), "not x, y, z triples"),
    "state status": (_with("dreus.v1.UavState", status=0), "status unspecified"),
    "camera jpeg": (_with("dreus.v1.CameraFrame", jpeg=b"\x89PNG...."), "not a JPEG"),
    "camera size": (_with("dreus.v1.CameraFrame", width=0), "frame size"),
    "camera view": (_with("dreus.v1.CameraFrame", view_cells=float("nan")), "view_cells"),
    "truth boxes": (_with("dreus.v1.CameraTruth", boxes=[1.0, 2.0]), "box values"),
    "job stage": (_with("dreus.v1.PerceptionJob", stage="paint"), "stage 'paint'"),
    "job frame": (lambda: perception_pb2.PerceptionJob(schema=1, job_id=1, stage="detect"), "without a frame"),
    "job bad frame": (lambda: perception_pb2.PerceptionJob(schema=1, job_id=1, stage="detect", frame=_frame().__class__(
        schema=1, jpeg=b"PNG", width=4, height=4, cell_m=1.0)), "not a JPEG"),
    "result emotions": (lambda: perception_pb2.PerceptionResult(schema=1, stage="describe", described=[
        perception_pb2.Described(track_id=1, emotion_scores=[0.5] * 3)]), "3 emotion scores"),
    "ready stage": (_with("dreus.v1.WorkerReady", stage=""), "stage ''"),
    "link rule drop": (lambda: chaos_pb2.LinkRules(schema=1, rules=[chaos_pb2.LinkRules.Rule(
        role="uav", pattern="dreus/**", drop=1.5)]), "drop: must be in"),
    "link rule pattern": (lambda: chaos_pb2.LinkRules(schema=1, rules=[chaos_pb2.LinkRules.Rule(
        role="uav", pattern="a//b")]), "empty chunk"),
    "link rule role": (lambda: chaos_pb2.LinkRules(schema=1, rules=[chaos_pb2.LinkRules.Rule(pattern="a")]),
                       "without a role"),
    "person box": (_bad_person(x0=50.0), "out of order"),
    "person confidence": (_bad_person(confidence=1.5), "confidence 1.5"),
    "person keypoints": (_bad_person(keypoints=[1.0, 2.0]), "triples"),
    "sighting write_id": (_with("dreus.v1.Sighting", write_id=""), "write_id is empty"),
    "sighting emotions": (_with("dreus.v1.Sighting", emotion_scores=[0.5] * 6), "6 emotion scores"),
    "sighting encoding": (_with("dreus.v1.Sighting", encoding=[0.0] * 127), "encoding of length 127"),
    "sighting nan": (_with("dreus.v1.Sighting", x=float("nan")), "non-finite"),
    "cells write_id": (_with("dreus.v1.CoveredCells", write_id=""), "write_id is empty"),
    "damage write_id": (_with("dreus.v1.DamageAssessment", write_id=""), "write_id is empty"),
    "damage severity": (_with("dreus.v1.DamageAssessment", severity=0), "severity unspecified"),
    "ack empty id": (_with("dreus.v1.Ack", write_ids=["a", ""]), "empty write_id"),
    "long write id": (_with("dreus.v1.Sighting", write_id="x" * 65), "longer than 64"),
    "reward map short": (_with("dreus.v1.RewardMap", rewards=b"\0" * 20), "bytes of rewards"),
    "tensor length": (_bad_tensor(data=b"\0" * 23), "23 bytes"),
    "tensor dtype": (_bad_tensor(dtype="complex64"), "unknown dtype"),
    "tensor shape": (_bad_tensor(shape=[2, 4]), "needs 32"),
    "tensor name": (_bad_tensor(name=""), "without a name"),
    "tensor twice": (_duplicate_tensor, "appears twice"),
    "experience": (_with("dreus.v1.LocalModel", experience=-1.0), "experience -1.0"),
}


@pytest.mark.parametrize("case", sorted(INVALID))
def test_validation_failures(case: str) -> None:
    make, words = INVALID[case]
    msg = make()
    err = _error(msg.SerializeToString(), type(msg), encoding_of(msg))
    assert err.kind == "invalid" and words in err.reason, err.reason
    with pytest.raises(ValidationError, match=words.replace("(", r"\(")):
        encode(msg)


def test_a_face_crop_is_a_checked_lossless_png() -> None:
    """The codec reads the PNG's size from its checked header; the pixels come back bit for bit."""
    assert codec.png_size(PNG) == (8, 8) and codec.png_size(_png(5, 3)) == (5, 3)
    back = decode(encode(SAMPLES["dreus.v1.FaceCrops"]()), perception_pb2.FaceCrops)
    pixels = cv2.imdecode(np.frombuffer(back.faces[0].image, np.uint8), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(pixels, CROP_PIXELS)


def test_empty_optional_lists_are_valid() -> None:
    msg = _with("dreus.v1.Sighting", emotion_scores=[], encoding=[])()
    assert decode(encode(msg), db_pb2.Sighting) == msg


# --------------------------------------------------------------------------- bit-exact arrays


def _special_float32(n: int = 64) -> np.ndarray:
    bits = np.random.default_rng(1).integers(0, 2**32, n, dtype=np.uint64).astype(np.uint32)
    # quiet and signalling NaNs with payloads, -0.0, the smallest denormal, +inf, -inf
    bits[:6] = [0x7FC00001, 0xFFBADBAD, 0x80000000, 0x00000001, 0x7F800000, 0xFF800000]
    return bits.view(np.float32)


def test_observation_round_trip_is_bit_exact() -> None:
    values = _special_float32().reshape(4, 16)
    msg = decode(encode(codec.obs_to_msg(5, 1, 2, values)), world_pb2.Observation)
    assert (msg.tick, msg.episode, msg.uav_id, msg.dim) == (5, 1, 2, 64)
    back = codec.msg_to_obs(msg)
    assert back.dtype == np.float32 and back.shape == (64,) and back.flags.writeable
    assert np.array_equal(back.view(np.uint32), values.reshape(-1).view(np.uint32))
    assert msg.values == values.astype("<f4").tobytes()
    with pytest.raises(ValidationError):
        codec.msg_to_obs(world_pb2.Observation(dim=3, values=b"\0" * 8))


def _bits(t: torch.Tensor) -> torch.Tensor:
    """The tensor's raw bytes, so NaN payloads and -0.0 compare too."""
    return t.contiguous().reshape(-1).view(torch.uint8) if t.numel() else torch.empty(0, dtype=torch.uint8)


def test_tensor_round_trip_is_bit_exact() -> None:
    g = torch.Generator().manual_seed(0)
    weird = torch.from_numpy(_special_float32())
    state = {
        "w": torch.randn(16, 8, generator=g, requires_grad=True),
        "special": weird,
        "t": torch.randn(5, 7, generator=g).t(),  # not contiguous
        "half": torch.randn(9, generator=g).half(),
        "bf16": torch.randn(3, 3, generator=g).bfloat16(),
        "f64": torch.randn(4, generator=g, dtype=torch.float64),
        "i64": torch.tensor([-(2**62), 0, 2**62]),
        "u8": torch.arange(256, dtype=torch.uint8),
        "mask": torch.tensor([True, False, True]),
        "scalar": torch.tensor(3.5),
        "empty": torch.zeros(0, 4),
    }
    msgs = codec.tensors_to_msgs(state)
    model = fl_pb2.LocalModel(round=1, uav_id=0, experience=10.0, tensors=msgs)
    back = codec.msgs_to_tensors(decode(encode(model), fl_pb2.LocalModel).tensors)
    assert list(back) == list(state)
    for name, t in state.items():
        b = back[name]
        assert b.dtype == t.dtype and b.shape == t.shape and not b.requires_grad, name
        assert torch.equal(_bits(b), _bits(t.detach())), name
    back["w"].add_(1.0)  # writable, and not sharing memory with the message or the input
    assert not torch.equal(back["w"], state["w"].detach())


def test_tensor_helpers_refuse_unsupported_and_invalid() -> None:
    with pytest.raises(ValueError, match="cannot go on the bus"):
        codec.tensors_to_msgs({"c": torch.zeros(2, dtype=torch.complex64)})
    bad = _tensor()
    bad.data = bad.data[:-1]
    with pytest.raises(ValidationError, match="bytes"):
        codec.msgs_to_tensors([bad])


def test_byteswap_matches_numpy_big_endian() -> None:
    values = _special_float32(8)
    swapped = codec._byteswap(values.astype("<f4").tobytes(), 4)
    assert swapped == values.astype(">f4").tobytes()
    assert codec._byteswap(b"\x01\x02", 1) == b"\x01\x02"


# --------------------------------------------------------------------------- generated code


def test_committed_generated_code_is_current() -> None:
    assert protogen.check() == []
    done = subprocess.run([sys.executable, "-m", "services.common.protogen", "--check"], cwd=REPO,
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def _proto_copy(tmp_path: Path) -> Path:
    copy = tmp_path / "proto"
    shutil.copytree(protogen.PROTO_DIR, copy)
    return copy


def test_check_detects_a_proto_changed_without_regenerating(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    proto = _proto_copy(tmp_path)
    v1 = proto / "dreus" / "v1"
    text = (v1 / "world.proto").read_text()
    (v1 / "world.proto").write_text(text.replace("deadline_ms = 6;", "deadline_ms = 6;\n  bool late = 99;"))
    (v1 / "fl.proto").unlink()
    (v1 / "extra.proto").write_text('syntax = "proto3";\npackage dreus.v1;\nmessage E {}\n')
    problems = protogen.check(protogen.PB_DIR, proto)
    assert "stale: dreus/v1/world_pb2.py" in problems and "stale: dreus/v1/world_pb2.pyi" in problems
    assert "extra: dreus/v1/fl_pb2.py" in problems and "missing: dreus/v1/extra_pb2.py" in problems
    assert not any("db_pb2" in p or "perception_pb2" in p for p in problems)
    assert protogen.main(["--check", "--proto-dir", str(proto)]) == 1
    assert "stale: dreus/v1/world_pb2.py" in capsys.readouterr().err


def test_write_makes_a_folder_current(tmp_path: Path) -> None:
    out = tmp_path / "pb"
    shutil.copytree(protogen.PB_DIR, out, ignore=shutil.ignore_patterns("__pycache__"))
    (out / "dreus" / "v1" / "old_pb2.py").write_text("# from a removed proto\n")
    (out / "dreus" / "v1" / "world_pb2.py").write_text("# edited by hand\n")
    changes = protogen.write(out)
    assert changes == ["wrote: dreus/v1/world_pb2.py", "removed: dreus/v1/old_pb2.py"]
    assert protogen.check(out) == []


def test_cross_file_imports_are_rewritten_and_import(tmp_path: Path) -> None:
    proto = _proto_copy(tmp_path)
    (proto / "dreus" / "v1" / "extra.proto").write_text(
        'syntax = "proto3";\npackage dreus.v1;\nimport "dreus/v1/world.proto";\n'
        "message Wrapped { uint32 schema = 1; Tick tick = 2; }\n")
    files = protogen.generate(tmp_path / "gen", proto)
    assert Path("dreus/v1/extra_pb2.py") in files and Path("__init__.py") in files
    for suffix in (".py", ".pyi"):
        text = (tmp_path / "gen" / "dreus" / "v1" / f"extra_pb2{suffix}").read_text()
        assert "from . import world_pb2" in text and "from dreus" not in text
    script = ("from gen.dreus.v1 import extra_pb2; m = extra_pb2.Wrapped(tick={'tick': 5}); "
              "print(type(m).__module__, m.tick.tick, type(m.tick).__module__)")
    done = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["gen.dreus.v1.extra_pb2", "5", "gen.dreus.v1.world_pb2"]


def test_relative_import_spec() -> None:
    assert protogen._relative(["dreus", "v1"], ["dreus", "v1"]) == "."
    assert protogen._relative(["dreus", "v2"], ["dreus", "v1"]) == "..v1"
    assert protogen._relative(["dreus", "v1"], ["dreus"]) == ".."
