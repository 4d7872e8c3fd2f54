"""Encode and decode the protobuf payloads of the bus, and refuse the ones a service must not act on.

Every payload is one message of package ``dreus.v1`` (schemas in ``proto/``) whose first field is
``uint32 schema = 1``. A service never trusts bytes off the bus: ``decode`` checks, in this order,
that the Zenoh encoding names the expected type, that the bytes parse, that the schema version is one
this code understands, and that the content passes the type's validation hook. Anything else raises
:class:`DecodeError` with a ``kind`` (one of :data:`DECODE_ERROR_KINDS`, a bounded label to count by)
and a short reason to log, so that a bad payload is dropped, counted and logged, never a crash.

Why the checks beyond parsing: proto3 parses almost any bytes of a wire-compatible type, and an
all-default message (schema 0) is what a foreign or empty payload turns into; the schema field and
the encoding's type name are what tell them apart. The validation hooks encode the invariants that
the consumers index with (observation length, action range, tensor sizes), so a consumer can use a
decoded message without re-checking.

``torch`` is imported only by the tensor helpers, so services without learning (db, perception)
do not pay for it.
"""

from __future__ import annotations

import math
import struct
import sys
import zlib
from collections.abc import Callable, Iterable, Mapping
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
from google.protobuf import message as _pb_message

from services.common.actions import N_ACTIONS
from services.common.pb.dreus.v1 import chaos_pb2, db_pb2, fl_pb2, perception_pb2, world_pb2

if TYPE_CHECKING:
    import torch

Message = _pb_message.Message
M = TypeVar("M", bound=Message)

#: The schema version this code writes and the newest it reads.
SCHEMA_VERSION = 1
#: Zenoh encoding of every payload; the message's full name follows after ``;``.
ENCODING_PREFIX = "application/protobuf"
#: The ``kind`` of a :class:`DecodeError`.
DECODE_ERROR_KINDS = ("encoding", "parse", "schema", "invalid")
#: Emotion labels, in the order of ``Sighting.emotion_scores``.
EMOTIONS = ("angry", "disgust", "fear", "happy", "neutral", "sad", "surprise")
#: Longest ``write_id`` (the database's key column).
WRITE_ID_MAX = 64
#: Length of ``Sighting.encoding`` (a face embedding).
FACE_ENCODING_DIM = 128
#: ``Tensor.dtype`` names (torch's, without ``torch.``) and their item sizes in bytes.
DTYPE_SIZES: dict[str, int] = {
    "float64": 8, "float32": 4, "float16": 2, "bfloat16": 2,
    "int64": 8, "int32": 4, "int16": 2, "int8": 1, "uint8": 1, "bool": 1,
}

# Re-exported so callers need one import: ``from services.common.codec import Tick, encode``.
Tick = world_pb2.Tick
Observation = world_pb2.Observation
Action = world_pb2.Action
UavState = world_pb2.UavState
CameraFrame = world_pb2.CameraFrame
CameraTruth = world_pb2.CameraTruth
PersonBoxes = perception_pb2.PersonBoxes
FaceCrops = perception_pb2.FaceCrops
PerceptionJob = perception_pb2.PerceptionJob
PerceptionResult = perception_pb2.PerceptionResult
Described = perception_pb2.Described
WorkerReady = perception_pb2.WorkerReady
PerceptionStats = perception_pb2.PerceptionStats
Sighting = db_pb2.Sighting
CoveredCells = db_pb2.CoveredCells
DamageAssessment = db_pb2.DamageAssessment
Ack = db_pb2.Ack
RewardMap = db_pb2.RewardMap
KnownSurvivor = db_pb2.KnownSurvivor
KnownSurvivors = db_pb2.KnownSurvivors
Tensor = fl_pb2.Tensor
LocalModel = fl_pb2.LocalModel
GlobalModel = fl_pb2.GlobalModel
LinkRules = chaos_pb2.LinkRules

_MODULES = (world_pb2, perception_pb2, db_pb2, fl_pb2, chaos_pb2)
_JPEG_SOI = b"\xff\xd8\xff"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: Largest side of a face crop, px: a crop is cut from a frame, and frames past 8192 px are refused
#: (``services.perception.detector.MAX_SIDE``); the bound keeps a forged header from asking for gigabytes.
FACE_CROP_MAX_SIDE = 8192
_BIG_ENDIAN = sys.byteorder == "big"
#: A sighting's face thumbnail (``Sighting.face_jpeg``): the most bytes and the largest side, px. The perception
#: chain writes 64 px, quality 80 (about 2-3 KB); anything over these is refused (dropped and counted, the sighting
#: kept), so a survivor's stored face stays small and one forged message cannot fill the database.
FACE_JPEG_MAX_BYTES = 16 * 1024
FACE_JPEG_MAX_SIDE = 64
_JPEG_SOF = frozenset({0xC0, 0xC1, 0xC2})  # baseline, extended, progressive (Huffman): what a browser shows


def _payload_types() -> dict[str, type[Message]]:
    """Every top-level message with a ``schema`` field, by full name: derived, so none is forgotten."""
    found: dict[str, type[Message]] = {}
    for module in _MODULES:
        for desc in module.DESCRIPTOR.message_types_by_name.values():
            if "schema" in desc.fields_by_name:
                found[desc.full_name] = getattr(module, desc.name)
    return found


#: Full name (``dreus.v1.Tick``) -> class, for every payload message.
MESSAGES: dict[str, type[Message]] = _payload_types()
_PAYLOAD_CLASSES = frozenset(MESSAGES.values())


class DecodeError(ValueError):
    """A payload a service must drop. ``kind`` is a bounded label to count by, ``reason`` a log line."""

    def __init__(self, kind: str, reason: str) -> None:
        super().__init__(reason)
        self.kind = kind
        self.reason = reason


class ValidationError(ValueError):
    """A message whose content breaks its type's invariants (raised by ``validate`` and ``encode``)."""


def _full_name(msg_or_type: Message | type[Message]) -> str:
    name = msg_or_type.DESCRIPTOR.full_name
    if name not in MESSAGES:
        raise TypeError(f"{name} is not a bus payload (no schema field)")
    return name


def encoding_of(msg_or_type: Message | type[Message]) -> str:
    """The Zenoh encoding string of a payload type, e.g. ``application/protobuf;dreus.v1.Tick``.

    Publishers set it so that a subscriber (or a recorder, or a human with ``z_sub``) knows the type
    without guessing from the key.
    """
    return f"{ENCODING_PREFIX};{_full_name(msg_or_type)}"


def _named_type(encoding: object) -> str | None:
    """The message name in an encoding string, None for a bare ``application/protobuf``.

    Accepts anything whose ``str`` is the encoding (a ``zenoh.Encoding`` works as it is).
    """
    text = str(encoding).strip()
    base, _, schema = text.partition(";")
    if base.strip() != ENCODING_PREFIX:
        raise DecodeError("encoding", f"encoding {text!r} is not {ENCODING_PREFIX}")
    return schema.strip() or None


# --------------------------------------------------------------------------- validation hooks

_Validator = Callable[[Any], str | None]
_VALIDATORS: dict[type[Message], _Validator] = {}


def validator(cls: type[Message]) -> Callable[[_Validator], _Validator]:
    """Register a hook for ``cls``: it returns None when the message is fine, else a short reason."""

    def register(fn: _Validator) -> _Validator:
        _VALIDATORS[cls] = fn
        return fn

    return register


def problem(msg: Message) -> str | None:
    """Why ``msg`` is invalid, or None. The hooks of :func:`validator`; types without one are fine."""
    hook = _VALIDATORS.get(type(msg))
    return hook(msg) if hook is not None else None


def validate(msg: Message) -> None:
    """Raise :class:`ValidationError` (with the reason) when ``msg`` breaks its type's invariants."""
    reason = problem(msg)
    if reason is not None:
        raise ValidationError(f"{msg.DESCRIPTOR.name}: {reason}")


def _finite(*values: float) -> bool:
    return all(map(math.isfinite, values))  # map: no generator frame per value (a sighting has 140)


def _box_problem(x0: float, y0: float, x1: float, y1: float) -> str | None:
    if not _finite(x0, y0, x1, y1):
        return "box has a non-finite corner"
    if x0 > x1 or y0 > y1:
        return f"box corners out of order ({x0}, {y0}, {x1}, {y1})"
    return None


def _tensor_problem(t: Any) -> str | None:
    if not t.name:
        return "tensor without a name"
    size = DTYPE_SIZES.get(t.dtype)
    if size is None:
        return f"tensor {t.name!r}: unknown dtype {t.dtype!r}"
    expected = math.prod(t.shape) * size
    if len(t.data) != expected:
        return f"tensor {t.name!r}: {len(t.data)} bytes, shape {list(t.shape)} x {t.dtype} needs {expected}"
    return None


def _tensors_problem(tensors: Iterable[Any]) -> str | None:
    names: set[str] = set()
    for t in tensors:
        reason = _tensor_problem(t)
        if reason is not None:
            return reason
        if t.name in names:
            return f"tensor {t.name!r} appears twice"
        names.add(t.name)
    return None


@validator(Tick)
def _tick(m: Any) -> str | None:
    if not m.mission:
        return "mission is empty"
    if not (math.isfinite(m.world_time_s) and m.world_time_s >= 0):
        return f"world_time_s {m.world_time_s} is not a finite time"
    if len(m.debris) % 3:
        return f"debris has {len(m.debris)} numbers, not x, y, z triples"
    return None


@validator(Observation)
def _observation(m: Any) -> str | None:
    if m.dim == 0:
        return "dim is 0"
    if len(m.values) != 4 * m.dim:
        return f"{len(m.values)} value bytes for dim {m.dim} (needs {4 * m.dim})"
    return None


@validator(Action)
def _action(m: Any) -> str | None:
    return None if m.action < N_ACTIONS else f"action {m.action} out of range 0..{N_ACTIONS - 1}"


@validator(UavState)
def _uav_state(m: Any) -> str | None:
    if m.status == UavState.STATUS_UNSPECIFIED:
        return "status unspecified"
    return None if _finite(m.reward) else "reward is not finite"


@validator(CameraFrame)
def _camera_frame(m: Any) -> str | None:
    if not m.jpeg.startswith(_JPEG_SOI):
        return "jpeg is not a JPEG image"
    if m.width == 0 or m.height == 0:
        return f"frame size {m.width}x{m.height}"
    if not (math.isfinite(m.cell_m) and m.cell_m > 0):
        return f"cell_m {m.cell_m} is not a positive size"
    if not (math.isfinite(m.view_cells) and m.view_cells >= 0):
        return f"view_cells {m.view_cells} is not a size"
    return None if _finite(m.x, m.y, m.z, m.time_s) else "pose is not finite"


@validator(CameraTruth)
def _camera_truth(m: Any) -> str | None:
    n = len(m.survivor_ids)
    if len(m.boxes) != 4 * n or len(m.face) != n:
        return f"{n} survivors with {len(m.boxes)} box values and {len(m.face)} face flags (needs {4 * n} and {n})"
    return None if _finite(*m.boxes) else "a non-finite box"


PERCEPTION_STAGES = ("detect", "face", "describe")


@validator(PerceptionJob)
def _perception_job(m: Any) -> str | None:
    if m.stage not in PERCEPTION_STAGES:
        return f"stage {m.stage!r} is not one of {', '.join(PERCEPTION_STAGES)}"
    if m.stage in ("detect", "face") and not m.HasField("frame"):
        return f"a {m.stage} job without a frame"
    parts = [p for p in (m.frame, m.persons, m.faces) if p.ByteSize()]
    return next((r for r in map(problem, parts) if r is not None), None)


@validator(PerceptionResult)
def _perception_result(m: Any) -> str | None:
    if m.stage not in PERCEPTION_STAGES:
        return f"stage {m.stage!r} is not one of {', '.join(PERCEPTION_STAGES)}"
    for d in m.described:
        if len(d.emotion_scores) not in (0, len(EMOTIONS)):
            return f"track {d.track_id}: {len(d.emotion_scores)} emotion scores (needs 0 or {len(EMOTIONS)})"
        if len(d.encoding) not in (0, FACE_ENCODING_DIM):
            return f"track {d.track_id}: encoding of length {len(d.encoding)} (needs 0 or {FACE_ENCODING_DIM})"
        if not _finite(*d.emotion_scores, *d.encoding):
            return f"track {d.track_id}: a non-finite number"
    parts = [p for p in (m.persons, m.faces) if p.ByteSize()]
    return next((r for r in map(problem, parts) if r is not None), None)


@validator(LinkRules)
def _link_rules(m: Any) -> str | None:
    from services.common.shaper import LinkRule

    for r in m.rules:
        try:
            LinkRule(r.pattern, r.drop, r.delay_ms, r.jitter_ms, r.stall, r.cut, r.keep_order)
        except ValueError as err:
            return f"rule for {r.role or '?'} on {r.pattern!r}: {err}"
        if not r.role:
            return f"rule on {r.pattern!r} without a role (use '*' for all)"
    return None


@validator(WorkerReady)
def _worker_ready(m: Any) -> str | None:
    return None if m.stage in PERCEPTION_STAGES else f"stage {m.stage!r} is not one of {', '.join(PERCEPTION_STAGES)}"


@validator(PersonBoxes)
def _person_boxes(m: Any) -> str | None:
    for p in m.persons:
        reason = _box_problem(p.x0, p.y0, p.x1, p.y1)
        if reason is not None:
            return f"track {p.track_id}: {reason}"
        if not 0.0 <= p.confidence <= 1.0:
            return f"track {p.track_id}: confidence {p.confidence} outside [0, 1]"
        if len(p.keypoints) % 3:
            return f"track {p.track_id}: {len(p.keypoints)} keypoint values, not (x, y, score) triples"
    return None


def png_size(data: bytes) -> tuple[int, int]:
    """(width, height) of an 8-bit, 3-channel PNG (what ``cv2.imencode(".png")`` writes for a BGR image).

    Raises ValueError naming the first thing wrong: not a PNG, another kind of PNG (grey, alpha, 16-bit,
    palette), a side of 0 or over :data:`FACE_CROP_MAX_SIDE`, or a chunk cut short, with a bad checksum, or
    after IEND. Every chunk's CRC is checked (zlib, ~10 us for a 12 KB crop), so a flipped or truncated
    byte is refused here rather than by the decoder; only a forged, checksummed stream still fails there.
    """
    if not data.startswith(_PNG_SIGNATURE):
        raise ValueError("not a PNG image")
    pos, size, idat = len(_PNG_SIGNATURE), None, False
    while True:
        if pos + 12 > len(data):
            raise ValueError("PNG cut short (no IEND)")
        length, kind = struct.unpack_from(">I4s", data, pos)
        end = pos + 12 + length
        if end > len(data):
            raise ValueError(f"PNG chunk {kind!r} cut short")
        body = data[pos + 8:end - 4]
        if zlib.crc32(kind + body) != struct.unpack_from(">I", data, end - 4)[0]:
            raise ValueError(f"PNG chunk {kind!r} fails its checksum")
        if size is None:
            if kind != b"IHDR" or length != 13:
                raise ValueError("PNG without IHDR first")
            w, h, depth, colour, compression, filtering, interlace = struct.unpack(">IIBBBBB", body)
            if (depth, colour) != (8, 2) or compression or filtering or interlace > 1:
                raise ValueError(f"PNG of bit depth {depth}, colour type {colour}: needs 8-bit RGB (type 2)")
            if not (1 <= w <= FACE_CROP_MAX_SIDE and 1 <= h <= FACE_CROP_MAX_SIDE):
                raise ValueError(f"PNG of {w}x{h} px (sides 1..{FACE_CROP_MAX_SIDE})")
            size = (w, h)
        idat |= kind == b"IDAT"
        pos = end
        if kind == b"IEND":
            break
    if not idat:
        raise ValueError("PNG without image data")
    if pos != len(data):
        raise ValueError(f"{len(data) - pos} bytes after the PNG's IEND")
    return size


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) of a JPEG with 8-bit samples and 1 or 3 components, read from its frame header.

    Raises ValueError naming the first thing wrong: not a JPEG (no SOI), a segment cut short or without its
    marker, no frame header (SOF0-2) before the scan, another precision or component count, a side of 0 or over
    :data:`FACE_JPEG_MAX_SIDE`, no scan, or data that does not end with EOI (a truncated file). A structural
    check only (microseconds, no decoder): what passes is a whole JPEG a browser can show.
    """
    if not data.startswith(_JPEG_SOI):
        raise ValueError("not a JPEG image")
    pos, size, n = 2, None, len(data)
    while True:
        while pos < n and data[pos] == 0xFF and pos + 1 < n and data[pos + 1] == 0xFF:
            pos += 1  # fill bytes
        if pos + 4 > n or data[pos] != 0xFF:
            raise ValueError(f"JPEG segment at byte {pos} is cut short or has no marker")
        marker, length = data[pos + 1], struct.unpack_from(">H", data, pos + 2)[0]
        if length < 2 or pos + 2 + length > n:
            raise ValueError(f"JPEG segment 0x{marker:02X} at byte {pos} is cut short")
        if marker in _JPEG_SOF:
            if length < 8:
                raise ValueError("JPEG frame header cut short")
            precision, h, w, comps = struct.unpack_from(">BHHB", data, pos + 4)
            if precision != 8 or comps not in (1, 3):
                raise ValueError(f"JPEG of {precision}-bit samples and {comps} components (needs 8-bit, 1 or 3)")
            if not (1 <= w <= FACE_JPEG_MAX_SIDE and 1 <= h <= FACE_JPEG_MAX_SIDE):
                raise ValueError(f"JPEG of {w}x{h} px (sides 1..{FACE_JPEG_MAX_SIDE})")
            size = (w, h)
        elif 0xC3 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            raise ValueError(f"JPEG frame type 0x{marker:02X} (lossless or arithmetic coding) is not shown by browsers")
        if marker == 0xDA:  # start of scan: entropy-coded data to the end
            if size is None:
                raise ValueError("JPEG scan before its frame header")
            break
        if marker == 0xD9:
            raise ValueError("JPEG ends before its scan")
        pos += 2 + length
    if not data.endswith(b"\xff\xd9") or n < pos + 2 + length + 2:
        raise ValueError("JPEG cut short (no EOI after the scan)")
    return size


def face_jpeg_problem(data: bytes) -> str | None:
    """Why ``data`` cannot be a sighting's face thumbnail (``Sighting.face_jpeg``), or None (empty is fine: no face).

    The reason starts with a tag to count by (``too_large``, ``malformed``). Not a hook of the Sighting validator
    on purpose: a bad thumbnail must not cost the sighting it came with; its receivers drop the thumbnail alone.
    """
    if not data:
        return None
    if len(data) > FACE_JPEG_MAX_BYTES:
        return f"too_large: a face JPEG of {len(data)} bytes (at most {FACE_JPEG_MAX_BYTES})"
    try:
        jpeg_size(data)
    except ValueError as err:
        return f"malformed: {err}"
    return None


@validator(FaceCrops)
def _face_crops(m: Any) -> str | None:
    for f in m.faces:
        if f.format != FaceCrops.Face.PNG:
            return f"track {f.track_id}: image format {f.format} is not PNG"
        try:
            w, h = png_size(f.image)
        except ValueError as err:
            return f"track {f.track_id}: image: {err}"
        reason = _box_problem(f.x0, f.y0, f.x1, f.y1)
        if reason is not None:
            return f"track {f.track_id}: {reason}"
        if not _finite(f.crop_x0, f.crop_y0):
            return f"track {f.track_id}: crop corner is not finite"
        if not (f.crop_x0 <= f.x0 and f.crop_y0 <= f.y0 and f.x1 <= f.crop_x0 + w and f.y1 <= f.crop_y0 + h):
            return (f"track {f.track_id}: face box ({f.x0}, {f.y0}, {f.x1}, {f.y1}) is not inside its {w}x{h} crop"
                    f" at ({f.crop_x0}, {f.crop_y0})")
        if not _finite(f.ground_x, f.ground_y):
            return f"track {f.track_id}: ground position is not finite"
        if not 0.0 <= f.pad_grey <= 255.0:
            return f"track {f.track_id}: pad_grey {f.pad_grey} is not a grey level (0-255)"
    return None


def _write_id_problem(write_id: str) -> str | None:
    if not write_id:
        return "write_id is empty"
    return f"write_id longer than {WRITE_ID_MAX} characters" if len(write_id) > WRITE_ID_MAX else None


@validator(Sighting)
def _sighting(m: Any) -> str | None:
    if (reason := _write_id_problem(m.write_id)) is not None:
        return reason
    if len(m.emotion_scores) not in (0, len(EMOTIONS)):
        return f"{len(m.emotion_scores)} emotion scores (needs 0 or {len(EMOTIONS)})"
    if len(m.encoding) not in (0, FACE_ENCODING_DIM):
        return f"encoding of length {len(m.encoding)} (needs 0 or {FACE_ENCODING_DIM})"
    if not _finite(m.x, m.y, m.time_s, *m.emotion_scores, *m.encoding):
        return "a non-finite number"
    return None if 0.0 <= m.confidence <= 1.0 else f"confidence {m.confidence} outside [0, 1]"


@validator(CoveredCells)
def _covered_cells(m: Any) -> str | None:
    return _write_id_problem(m.write_id)


@validator(DamageAssessment)
def _damage(m: Any) -> str | None:
    if (reason := _write_id_problem(m.write_id)) is not None:
        return reason
    return None if m.severity != DamageAssessment.SEVERITY_UNSPECIFIED else "severity unspecified"


@validator(Ack)
def _ack(m: Any) -> str | None:
    return None if all(m.write_ids) else "an empty write_id"


@validator(RewardMap)
def _reward_map(m: Any) -> str | None:
    if len(m.rewards) != 4 * m.size_x * m.size_y:
        return f"{len(m.rewards)} bytes of rewards for a {m.size_x} x {m.size_y} map (needs {4 * m.size_x * m.size_y})"
    return None


@validator(KnownSurvivors)
def _known_survivors(m: Any) -> str | None:
    bad = [s.id for s in m.survivors if not _finite(s.x, s.y, s.last_seen_s, s.priority)]
    return f"survivor {bad[0]}: a non-finite number" if bad else None


@validator(LocalModel)
def _local_model(m: Any) -> str | None:
    if not (math.isfinite(m.experience) and m.experience >= 0):
        return f"experience {m.experience} is not a finite weight >= 0"
    return _tensors_problem(m.tensors)


@validator(GlobalModel)
def _global_model(m: Any) -> str | None:
    return _tensors_problem(m.tensors)


# --------------------------------------------------------------------------- encode / decode


def encode(msg: Message, *, check: bool = True) -> bytes:
    """Serialize a payload, stamping ``schema = SCHEMA_VERSION`` when unset (it mutates ``msg``).

    Validates first (``check``) so that a producer bug raises :class:`ValidationError` at its source
    instead of being dropped silently by every consumer.
    """
    _full_name(msg)
    if msg.schema == 0:
        msg.schema = SCHEMA_VERSION
    if check:
        validate(msg)
    return msg.SerializeToString()


def decode(payload: bytes | bytearray | memoryview, expected: type[M], encoding: str | None = None) -> M:
    """Parse and check one payload of type ``expected``; raise :class:`DecodeError` when it must be dropped.

    ``encoding`` is the sample's encoding (a string, or a ``zenoh.Encoding``); None or empty skips
    that check (e.g. for bytes read from a file). A bare ``application/protobuf`` is accepted.
    """
    name = _full_name(expected)
    if encoding:
        named = _named_type(encoding)
        if named is not None and named != name:
            raise DecodeError("encoding", f"encoding names {named}, expected {name}")
    msg = expected()
    try:
        msg.ParseFromString(payload if isinstance(payload, bytes) else bytes(payload))
    except (_pb_message.DecodeError, ValueError) as err:
        raise DecodeError("parse", f"{name}: {len(payload)} bytes do not parse ({err})") from None
    if msg.schema == 0:
        raise DecodeError("schema", f"{name}: schema version missing")
    if msg.schema > SCHEMA_VERSION:
        raise DecodeError("schema", f"{name}: schema version {msg.schema} is newer than {SCHEMA_VERSION}")
    reason = problem(msg)
    if reason is not None:
        raise DecodeError("invalid", f"{name}: {reason}")
    return msg


def decode_any(payload: bytes | bytearray | memoryview, encoding: str) -> Message:
    """Decode a payload whose type is named only by its encoding (recorders, debugging tools)."""
    named = _named_type(encoding)
    if named is None or named not in MESSAGES:
        raise DecodeError("encoding", f"encoding {str(encoding)!r} names no known message")
    return decode(payload, MESSAGES[named], encoding)


# --------------------------------------------------------------------------- array helpers


def obs_to_msg(tick: int, episode: int, uav_id: int, values: np.ndarray) -> Observation:
    """An :class:`Observation` of ``values`` flattened to float32 little-endian (bit-exact for float32)."""
    flat = np.ascontiguousarray(values, dtype="<f4").reshape(-1)
    return Observation(schema=SCHEMA_VERSION, tick=tick, episode=episode, uav_id=uav_id, dim=flat.size,
                       values=flat.tobytes())


def msg_to_obs(msg: Observation) -> np.ndarray:
    """The observation vector of an :class:`Observation`: a new, writable float32 array of ``dim``."""
    reason = _observation(msg)
    if reason is not None:
        raise ValidationError(f"Observation: {reason}")
    return np.frombuffer(msg.values, dtype="<f4").astype(np.float32)


def _byteswap(raw: bytes, itemsize: int) -> bytes:
    """Reverse the byte order of each ``itemsize``-byte element (only big-endian hosts need it)."""
    if itemsize == 1 or not raw:
        return raw
    return np.frombuffer(raw, dtype=np.uint8).reshape(-1, itemsize)[:, ::-1].tobytes()


def _torch_dtypes() -> dict[str, torch.dtype]:
    import torch

    return {name: getattr(torch, name) for name in DTYPE_SIZES}


def tensors_to_msgs(tensors: Mapping[str, torch.Tensor]) -> list[Tensor]:
    """:class:`Tensor` messages of a state dict, raw bytes (exact bits, any device, one copy each)."""
    import torch

    names = {dtype: name for name, dtype in _torch_dtypes().items()}
    out = []
    for name, t in tensors.items():
        dtype = names.get(t.dtype)
        if dtype is None:
            raise ValueError(f"tensor {name!r}: dtype {t.dtype} cannot go on the bus")
        flat = t.detach().to("cpu").contiguous().reshape(-1)
        raw = flat.view(torch.uint8).numpy().tobytes() if flat.numel() else b""
        if _BIG_ENDIAN:
            raw = _byteswap(raw, DTYPE_SIZES[dtype])
        out.append(Tensor(name=name, shape=list(t.shape), dtype=dtype, data=raw))
    return out


def msgs_to_tensors(msgs: Iterable[Tensor]) -> dict[str, torch.Tensor]:
    """A state dict of :class:`Tensor` messages: new CPU tensors, bit-exact; invalid ones raise."""
    import torch

    dtypes = _torch_dtypes()
    msgs = list(msgs)
    reason = _tensors_problem(msgs)
    if reason is not None:
        raise ValidationError(reason)
    out: dict[str, torch.Tensor] = {}
    for m in msgs:
        raw = m.data if not _BIG_ENDIAN else _byteswap(m.data, DTYPE_SIZES[m.dtype])
        if not raw:  # torch cannot view an empty byte tensor as a wider dtype
            out[m.name] = torch.empty(tuple(m.shape), dtype=dtypes[m.dtype])
            continue
        flat = torch.from_numpy(np.frombuffer(raw, dtype=np.uint8).copy())
        out[m.name] = flat.view(dtypes[m.dtype]).reshape(tuple(m.shape))
    return out
