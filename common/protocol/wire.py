"""The wire format: every message the processes exchange, as msgpack, in one place with one version number.

A message is a msgpack map ``{"v": FORMAT_VERSION, "kind": <kind>, <field>: <value>, ...}`` with an optional
``"crc32"`` (see below). Each kind is a dataclass here; its fields and their checks are declared once, in the
field's ``wire`` metadata, and both ``encode`` and ``decode`` read them from there.

Values on the wire:

    int, float, str          msgpack scalars (ints never bool; floats finite)
    numpy array              {"dtype": "<f2", "shape": [n, m], "data": <raw little-endian bytes, C order>}
    TransitionBatch          {"uncertainty_codec": "f16" | "u8", ["uncertainty_scale": float,]
                              "uncertainty_rows": (R, n_water) array, "uncertainty_row": (N,) int32,
                              "next_uncertainty_row": (N,) int32, <other field>: array}
    name -> array            a map (the network weights)
    name -> number           a map (the status counters and rates)

One kind per meaning, each on its own key (``common.protocol.keys``):

    Transitions              actor -> shard           N transitions with their initial priorities
    SampleRequest/-Reply     learner <-> shard        a sample query and its answer
    PriorityUpdate           learner -> shard         new priorities for sampled slot ids
    Weights, WeightsVersion  learner -> actors        the network weights; the announcement of a version
    Status                   any process, per period  its counters and rates, name -> number
    FlowSignal               shard -> actors          whether the shard takes inserts now, its inbox length
    EpisodeReport            actor -> learner         one finished episode's figures
    Stop                     launcher -> joined hosts the run is stopping
    JoinRequest/-Reply       host <-> learner         ids and the config for a joining host

A batch's uncertainty maps travel once each: ``uncertainty_rows`` holds the distinct maps, and transition
``i``'s ``uncertainty`` is ``uncertainty_rows[uncertainty_row[i]]`` (its ``next_uncertainty`` likewise). An
actor's message shares rows (a step's boats see one map, a step's next map is the next step's map: ~4x fewer
bytes); a sample reply gives each map its own row. ``decode`` unfolds the rows back into a ``TransitionBatch``
(after checking that ``N * n_water`` stays within ``MAX_ARRAY_ELEMENTS``). The rows travel as float16
(``"f16"``, the default: exact) or as uint8 with one scale per batch (``"u8"``: half the bytes, absolute
error <= scale / 2 <= 1/510); ``decode`` always returns float16. The navigation map and the position
channels are not sent: the map is fixed per run and the position one-hots are rebuilt from ``cells``
(``common.lake.obs.build_observations``).

``"crc32"`` (optional, ``encode(..., checksum=True)``) is ``zlib.crc32`` chained over the raw bytes of every
array of the message, in field order (a batch in ``TransitionBatch`` field order, weights by sorted name).

``decode`` trusts nothing: it checks the size, the msgpack structure (with msgpack's own length limits), the
version (an older one, ``1 <= v < FORMAT_VERSION``, is refused as an older lakefleet's: every host of a run
must speak one version) and kind, that exactly the declared keys are present, every type, every dtype against
the field's allow-list, every declared shape against the data length and ``MAX_ARRAY_ELEMENTS`` before an
array is built, finiteness and ranges, the cross-field lengths, and ``TransitionBatch.validate``. Any problem
raises ``WireError`` naming the field. Decoded arrays are read-only views into the payload; copy one to write
it.

A payload laid out exactly as ``encode`` writes it (no checksum; f16 maps; the kinds whose fields are all
integers, arrays and a batch: ``Transitions``, ``PriorityUpdate``, ``FlowSignal``) is read by a compiled
layout reader (``common.protocol.layout``) instead of msgpack's unpacker and the per-array checks of the
structure; the value checks after that are the same functions. Any other payload goes to the general decoder.

The field specifications, the array and batch codecs and the size limits are ``common.protocol.codec``;
the limits are its module constants, read at each call, so a process (or a test) may change them there.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np

from common.protocol import codec
from common.protocol import layout as layout_reader
from common.protocol.codec import (  # the parts the messages are made of
    _BATCH_ARRAYS,
    Array,
    ArrayMap,
    Batch,
    BatchShape,
    Float,
    Int,
    NumberMap,
    Spec,
    Str,
    WireError,
    _batch_of,
    _Buffers,
    _check_keys,
    _check_values,
    _decode_array_map,
    _decode_batch,
    _decode_number_map,
    _encode_array_map,
    _encode_batch,
    _short,
    _spec,
)
from common.protocol.keys import CHUNK_RE as _CHUNK_RE  # a run or host name: one key chunk
from common.protocol.transition import TransitionBatch

# 2: safe-heading masks and a demonstration flag; 3: a batch sends each distinct map once;
# 4: one typed message per meaning: FlowSignal, EpisodeReport, Stop beside Status
FORMAT_VERSION = 4

# Why a responder refuses a query (``transport.Refusal(code)``; the querier's ``QueryError.code``).
REFUSAL_NOT_READY = "not-ready"  # a replay table below its share of min_fill
REFUSAL_RATE_LIMITED = "rate-limited"  # the rate limiter: the actors lag behind the learner
REFUSAL_BAD_REQUEST = "bad-request"  # the query's payload was refused (and counted)
REFUSALS = (REFUSAL_NOT_READY, REFUSAL_RATE_LIMITED, REFUSAL_BAD_REQUEST)

_ROLE_RE = re.compile(r"[a-z][a-z0-9_]{0,31}")
_NETWORK_RE = re.compile(r"[A-Za-z0-9_.:\-]{1,64}")
_SIGNATURE_RE = re.compile(r"[0-9a-f]{16}")
MAX_JOIN_ROLES = 256  # actors, or shards, one host may ask for in a JoinRequest

# ----------------------------------------------------------------------------------------------------------
# The messages. Fields are declared once, with their wire specification.

_F32 = ("<f4",)
_F64 = ("<f8",)
_I64 = ("<i8",)


@dataclass
class Transitions:
    """Actor -> replay shard: ``N`` transitions with their initial priorities.

    ``weights_version`` is the version of the weights the actor acted with; ``seq`` counts this actor's
    messages from 0, so a shard can spot gaps and duplicates.
    """

    KIND: ClassVar[str] = "transitions"
    SAME_LENGTH: ClassVar[tuple[str, ...]] = ("priorities", "batch")

    actor_id: int = _spec(Int())
    seq: int = _spec(Int())
    weights_version: int = _spec(Int())
    priorities: np.ndarray = _spec(Array(_F32, lo=0.0))  # (N,) float32, >= 0
    batch: TransitionBatch = _spec(Batch(share_rows=True))


@dataclass
class SampleRequest:
    """Learner -> replay shard (a query): sample ``batch_size`` transitions with priorities^alpha; ``beta``
    is the learner's current importance-sampling exponent (for the shard's own statistics)."""

    KIND: ClassVar[str] = "sample_request"
    SAME_LENGTH: ClassVar[tuple[str, ...]] = ()

    request_id: int = _spec(Int())
    batch_size: int = _spec(Int(lo=1, hi=codec.MAX_BATCH))
    beta: float = _spec(Float(lo=0.0, hi=1.0))


@dataclass
class SampleReply:
    """Replay shard -> learner: the answer to a ``SampleRequest``.

    ``ids`` are the shard's slot ids (for ``PriorityUpdate``); ``probabilities`` are each sample's
    probability within the shard, ``priority / total_priority``; ``min_priority`` and ``size`` (transitions
    held) let the learner normalise importance weights over all shards.
    """

    KIND: ClassVar[str] = "sample_reply"
    SAME_LENGTH: ClassVar[tuple[str, ...]] = ("ids", "probabilities", "batch")

    request_id: int = _spec(Int())
    shard: int = _spec(Int())
    ids: np.ndarray = _spec(Array(_I64, lo=0))  # (N,) int64
    probabilities: np.ndarray = _spec(Array(_F64, lo=0.0, hi=1.0))  # (N,) float64
    total_priority: float = _spec(Float(lo=0.0))
    min_priority: float = _spec(Float(lo=0.0))
    size: int = _spec(Int())
    batch: TransitionBatch = _spec(Batch())


@dataclass
class PriorityUpdate:
    """Learner -> replay shard: new priorities for slot ids the shard sent in a ``SampleReply``."""

    KIND: ClassVar[str] = "priority_update"
    SAME_LENGTH: ClassVar[tuple[str, ...]] = ("ids", "priorities")

    ids: np.ndarray = _spec(Array(_I64, lo=0))  # (N,) int64
    priorities: np.ndarray = _spec(Array(_F64, lo=0.0))  # (N,) float64, >= 0


def weights_signature(network: str, arrays: Mapping[str, np.ndarray]) -> str:
    """16 hex digits naming the network kind and every tensor's name and shape (not its dtype: float16 and
    float32 copies of one network share a signature)."""
    layout = [network, [[name, list(np.shape(arrays[name]))] for name in sorted(arrays)]]
    return hashlib.sha256(json.dumps(layout).encode()).hexdigest()[:16]


@dataclass
class Weights:
    """Learner -> actors: the network weights, ``name -> array`` (float16 or float32, any shape).

    ``signature`` is ``weights_signature(network, arrays)``; the decoder checks it, and an actor compares it
    with its own network's before loading. Build one with ``Weights.build``.
    """

    KIND: ClassVar[str] = "weights"
    SAME_LENGTH: ClassVar[tuple[str, ...]] = ()

    version: int = _spec(Int())
    network: str = _spec(Str(_NETWORK_RE))
    signature: str = _spec(Str(_SIGNATURE_RE))
    arrays: dict[str, np.ndarray] = _spec(ArrayMap(("<f2", "<f4")))

    @classmethod
    def build(cls, version: int, network: str, arrays: Mapping[str, np.ndarray]) -> Weights:
        return cls(version, network, weights_signature(network, arrays), dict(arrays))


@dataclass
class WeightsVersion:
    """Learner -> actors: a small announcement that ``version`` of the weights is out."""

    KIND: ClassVar[str] = "weights_version"
    SAME_LENGTH: ClassVar[tuple[str, ...]] = ()

    version: int = _spec(Int())
    network: str = _spec(Str(_NETWORK_RE))
    signature: str = _spec(Str(_SIGNATURE_RE))


@dataclass
class Status:
    """Any process -> whoever listens: one period's counters and rates, ``name -> number``."""

    KIND: ClassVar[str] = "status"
    SAME_LENGTH: ClassVar[tuple[str, ...]] = ()

    role: str = _spec(Str(_ROLE_RE))
    id: int = _spec(Int())
    values: dict[str, int | float] = _spec(NumberMap())


@dataclass
class FlowSignal:
    """Replay shard -> actors: whether ``shard`` takes inserts now (``accepting`` 1; 0 while its inbox is past
    its high-water mark or it is stopping: send elsewhere) and ``queue``, the insert messages in its inbox."""

    KIND: ClassVar[str] = "flow_signal"
    SAME_LENGTH: ClassVar[tuple[str, ...]] = ()

    shard: int = _spec(Int())
    accepting: int = _spec(Int(lo=0, hi=1))
    queue: int = _spec(Int())


@dataclass
class EpisodeReport:
    """Actor -> learner: one finished episode of lake ``lake`` of actor ``actor`` (``actors.actor.EpisodeRecord``'s
    fields) and ``env_steps``, the fleet steps that actor has made so far, summed over its lakes.

    ``reward`` is the episode's return, ``length`` its steps, ``final_uncertainty`` the mean uncertainty over the
    whole grid at its end and ``final_water_uncertainty`` over the water, ``distance`` the mean distance
    between the boats at its end (cells), ``weights_version`` the weights the actor acted with."""

    KIND: ClassVar[str] = "episode_report"
    SAME_LENGTH: ClassVar[tuple[str, ...]] = ()

    actor: int = _spec(Int())
    lake: int = _spec(Int())
    reward: float = _spec(Float())
    length: int = _spec(Int())
    final_uncertainty: float = _spec(Float())
    final_water_uncertainty: float = _spec(Float())
    collisions: int = _spec(Int())
    distance: float = _spec(Float(lo=0.0))
    weights_version: int = _spec(Int())
    env_steps: int = _spec(Int())

    def as_floats(self) -> dict[str, float]:
        """Every field as a float, by name: the episode's columns of a ``metrics.csv`` row."""
        return {f.name: float(getattr(self, f.name)) for f in dataclasses.fields(self)}


@dataclass
class Stop:
    """The launcher of the learner's host -> every joined host: the run is stopping; ``by`` is the role that
    stops it (``"launcher"``)."""

    KIND: ClassVar[str] = "stop"
    SAME_LENGTH: ClassVar[tuple[str, ...]] = ()

    by: str = _spec(Str(_ROLE_RE))


@dataclass
class JoinRequest:
    """A joining host -> the learner (a query on ``join``): ``host`` asks for ``actors`` actor ids and
    ``shards`` shard ids (``lakefleet up --join``)."""

    KIND: ClassVar[str] = "join_request"
    SAME_LENGTH: ClassVar[tuple[str, ...]] = ()

    host: str = _spec(Str(_CHUNK_RE))
    actors: int = _spec(Int(lo=0, hi=MAX_JOIN_ROLES))
    shards: int = _spec(Int(lo=0, hi=MAX_JOIN_ROLES))


@dataclass
class JoinReply:
    """The learner -> a joining host: the run's name in the key layout, its resolved config (``config.toml``'s
    UTF-8 bytes, ``(L,)`` uint8: longer than a wire string may be), and the ids handed to that host: actors
    ``first_actor .. first_actor + actors - 1``, shards ``first_shard ..`` likewise; ``actors_total`` is how
    many actor ids the run has handed out (an actor's epsilon depends on it)."""

    KIND: ClassVar[str] = "join_reply"
    SAME_LENGTH: ClassVar[tuple[str, ...]] = ()

    run: str = _spec(Str(_CHUNK_RE))
    config: np.ndarray = _spec(Array(("|u1",)))
    first_actor: int = _spec(Int())
    actors: int = _spec(Int(lo=0, hi=MAX_JOIN_ROLES))
    actors_total: int = _spec(Int())
    first_shard: int = _spec(Int())
    shards: int = _spec(Int(lo=0, hi=MAX_JOIN_ROLES))

    def config_text(self) -> str:
        """The config as TOML text; ``WireError`` if its bytes are not UTF-8."""
        try:
            return bytes(np.asarray(self.config, dtype=np.uint8)).decode("utf-8")
        except UnicodeDecodeError as err:
            raise WireError("join_reply.config", f"not UTF-8 text ({err.reason})") from None


_KINDS = (Transitions, SampleRequest, SampleReply, PriorityUpdate, Weights, WeightsVersion, Status, FlowSignal,
          EpisodeReport, Stop, JoinRequest, JoinReply)
Message = (Transitions | SampleRequest | SampleReply | PriorityUpdate | Weights | WeightsVersion | Status | FlowSignal
           | EpisodeReport | Stop | JoinRequest | JoinReply)
MESSAGE_TYPES: dict[str, type] = {cls.KIND: cls for cls in _KINDS}
M = TypeVar("M", Transitions, SampleRequest, SampleReply, PriorityUpdate, Weights, WeightsVersion, Status,
            FlowSignal, EpisodeReport, Stop, JoinRequest, JoinReply)


_FIELDS = {cls: tuple((f.name, f.metadata["wire"]) for f in dataclasses.fields(cls)) for cls in MESSAGE_TYPES.values()}


_HAS_BATCH = {cls: any(isinstance(spec, Batch) for _, spec in specs) for cls, specs in _FIELDS.items()}
_MESSAGE_KEYS = {cls: {"v", "kind", *(name for name, _ in specs)} for cls, specs in _FIELDS.items()}


def _fields(cls: type) -> tuple[tuple[str, Spec], ...]:
    return _FIELDS[cls]


# ----------------------------------------------------------------------------------------------------------
# Encode and decode.


def encode(message: Message, *, uncertainty_codec: str = "f16", checksum: bool = False) -> bytes:
    """The msgpack bytes of ``message``. ``uncertainty_codec`` ("f16" | "u8") applies to a batch;
    ``checksum`` adds ``crc32``. Arrays of other dtypes are cast to the field's dtype; a batch must already
    have ``TransitionBatch.DTYPES``. Raises ``WireError`` for what cannot be encoded."""
    cls = type(message)
    if MESSAGE_TYPES.get(getattr(cls, "KIND", None)) is not cls:
        raise WireError("message", f"not a wire message: {cls.__name__}")
    kind = cls.KIND
    crc: _Buffers = []
    out: dict[str, Any] = {"v": FORMAT_VERSION, "kind": kind}
    for name, spec in _fields(cls):
        value = getattr(message, name)
        where = f"{kind}.{name}"
        if isinstance(spec, Array):
            out[name] = spec.encode(where, value, crc)
        elif isinstance(spec, Batch):
            out[name] = _encode_batch(where, value, uncertainty_codec, spec.share_rows, crc)
        elif isinstance(spec, ArrayMap):
            out[name] = _encode_array_map(where, spec, value, crc)
        elif isinstance(spec, NumberMap):
            out[name] = {str(k): int(v) if isinstance(v, int | np.integer) else float(v)
                         for k, v in value.items()}
        else:
            out[name] = spec.encode(where, value)
    if checksum:
        out["crc32"] = _crc32(crc)
    try:
        payload = msgpack.packb(out, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as err:
        raise WireError(kind, f"cannot pack: {err}") from None
    if len(payload) > codec.MAX_MESSAGE_BYTES:
        raise WireError(kind, f"{len(payload)} bytes exceed MAX_MESSAGE_BYTES={codec.MAX_MESSAGE_BYTES}")
    return payload


def _crc32(buffers: _Buffers) -> int:
    value = 0
    for buffer in buffers:
        value = zlib.crc32(buffer, value)
    return value


def unpack(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    """Payload -> the top-level msgpack map, with size and structure limits; no field checks."""
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise WireError("message", f"expected bytes, got {type(payload).__name__}")
    if len(payload) > codec.MAX_MESSAGE_BYTES:
        raise WireError("message", f"{len(payload)} bytes exceed MAX_MESSAGE_BYTES={codec.MAX_MESSAGE_BYTES}")
    try:
        value = msgpack.unpackb(
            payload, raw=False, strict_map_key=True, use_list=True, max_bin_len=codec.MAX_MESSAGE_BYTES,
            max_str_len=codec.MAX_STR_LEN, max_array_len=codec.MAX_LIST_LEN, max_map_len=codec.MAX_MAP_LEN,
            max_ext_len=0,
        )
    except (ValueError, TypeError, msgpack.UnpackException) as err:  # every msgpack error is one of these
        problem = f"not valid msgpack ({type(err).__name__}: {_short(str(err), 80)})"
        raise WireError("message", problem) from None
    if type(value) is not dict:
        raise WireError("message", f"expected a map, got {type(value).__name__}")
    version = value.get("v")
    if type(version) is int and 1 <= version < FORMAT_VERSION:  # a host left behind: say so, not just "bad"
        raise WireError("v", f"format version {version} is an older lakefleet's (this one speaks {FORMAT_VERSION}): "
                             "upgrade every host of the run")
    if type(version) is not int or version != FORMAT_VERSION:
        raise WireError("v", f"expected format version {FORMAT_VERSION}, got {_short(version)}")
    if type(value.get("kind")) is not str or value["kind"] not in MESSAGE_TYPES:
        raise WireError("kind", f"unknown message kind {_short(value.get('kind'))}")
    return value


def decode(payload: bytes | bytearray | memoryview, expect: type[M], *, shape: BatchShape | None = None,
           layout: bool = True) -> M:
    """Check ``payload`` in full and return it as an ``expect`` message (see the module docstring).

    ``shape`` is required for the kinds that carry a batch (``Transitions``, ``SampleReply``).
    Raises ``WireError`` naming the field on any problem.

    A payload laid out exactly as ``encode`` writes it (the insert messages of every actor: a shard's whole
    load) is read by the compiled layout reader (``common.protocol.layout``) instead of msgpack's unpacker and
    the per-field Python checks of the structure; the value checks are the same code either way. ``layout``
    False: always the general decoder (the twin the tests hold the layout reader to).
    """
    if shape is None and _HAS_BATCH[expect]:
        raise TypeError(f"decode: shape=BatchShape(...) is required to decode {expect.KIND}")
    fields = _read_layout(payload, expect, shape) if layout else None
    if fields is None:
        fields = _decode_fields(payload, expect, shape)
    return _message_of(expect, fields)


def _decode_fields(payload: bytes | bytearray | memoryview, expect: type, shape: BatchShape | None) -> dict[str, Any]:
    """The general decoder: msgpack's unpacker, then every field checked as its specification says."""
    value = unpack(payload)
    kind = value["kind"]
    if kind != expect.KIND:
        raise WireError("kind", f"expected {expect.KIND}, got {kind}")
    specs = _fields(expect)
    _check_keys(kind, value, _MESSAGE_KEYS[expect], optional=("crc32",))
    crc: _Buffers = []
    fields: dict[str, Any] = {}
    for name, spec in specs:
        where = f"{kind}.{name}"
        if isinstance(spec, Array):
            fields[name] = spec.decode(where, value[name], crc)
        elif isinstance(spec, Batch):
            assert shape is not None
            fields[name] = _decode_batch(where, value[name], shape, crc)
        elif isinstance(spec, ArrayMap):
            fields[name] = _decode_array_map(where, spec, value[name], crc)
        elif isinstance(spec, NumberMap):
            fields[name] = _decode_number_map(where, value[name])
        else:
            fields[name] = spec.decode(where, value[name])
    if "crc32" in value:
        sent = Int(hi=2**32 - 1).decode(f"{kind}.crc32", value["crc32"])
        if sent != _crc32(crc):
            raise WireError(f"{kind}.crc32", "checksum mismatch: the arrays were corrupted")
    return fields


def _message_of(expect: type[M], fields: dict[str, Any]) -> M:
    """The checks across fields, then the message."""
    kind = expect.KIND
    lengths = {name: len(fields[name]) for name in expect.SAME_LENGTH}
    if len(set(lengths.values())) > 1:
        raise WireError(kind, f"fields must have the same length, got {lengths}")
    if lengths and next(iter(lengths.values())) > codec.MAX_BATCH:
        raise WireError(kind, f"more than MAX_BATCH={codec.MAX_BATCH} transitions")
    message = expect(**fields)
    if isinstance(message, Weights):
        if message.signature != weights_signature(message.network, message.arrays):
            raise WireError(f"{kind}.signature", "does not match the network and the arrays' shapes")
    return message


# ----------------------------------------------------------------------------------------------------------
# The layout reader's side: a kind's layout as ``encode`` writes it, and the fields read through it.


@dataclass(frozen=True)
class _Layout:
    """A kind's layout program and, per field, its name in errors (``kind.field``) and where the reader leaves
    it: an ``Int``'s slot, an ``Array``'s ``(slot, dtype, ndim)``, a ``Batch``'s ``((wire field, (slot, dtype,
    ndim)), ...)`` (f16 maps)."""

    program: tuple[np.ndarray, np.ndarray, np.ndarray]
    slots: int
    version: int  # the slot of "v"
    fields: tuple[tuple[str, str, Spec, Any], ...]


def _layout_of(cls: type) -> _Layout | None:
    """The layout ``encode`` writes for ``cls`` without a checksum (f16 maps for a batch); None for the kinds
    with a string, a float or a map field, which the general decoder reads (none of them is frequent)."""
    specs = _fields(cls)
    if not all(isinstance(spec, Int) or (isinstance(spec, Array) and spec.ndim is not None)
               or isinstance(spec, Batch) for _, spec in specs):
        return None
    program = layout_reader.Program()
    program.map(2 + len(specs))
    program.str("v")
    version = program.uint()
    program.str("kind")
    program.str(cls.KIND)
    fields = []
    for name, spec in specs:
        program.str(name)
        label = f"{cls.KIND}.{name}"
        if isinstance(spec, Int):
            fields.append((name, label, spec, program.uint()))
        elif isinstance(spec, Array):
            dtype = spec.dtypes[0]
            fields.append((name, label, spec, (program.array(dtype, spec.ndim, np.dtype(dtype).itemsize),
                                               np.dtype(dtype), spec.ndim)))
        else:
            arrays = _BATCH_ARRAYS["f16"]
            program.map(1 + len(arrays))
            program.str("uncertainty_codec")
            program.str("f16")
            where = []
            for f, (dtype,), ndim in arrays:
                program.str(f)
                where.append((f, (program.array(dtype, ndim, np.dtype(dtype).itemsize), np.dtype(dtype), ndim)))
            fields.append((name, label, spec, tuple(where)))
    return _Layout(program.compile(), program.slots, version, tuple(fields))


_LAYOUTS = {cls: _layout_of(cls) for cls in MESSAGE_TYPES.values()}


def _view(payload: bytes, out: list[int], slot: int, dtype: np.dtype, ndim: int) -> np.ndarray:
    """The read-only array the layout reader found at ``slot`` of ``payload`` (its byte length was checked)."""
    if ndim == 1:
        return np.frombuffer(payload, dtype, out[slot + 1], out[slot])
    shape = out[slot + 1:slot + 1 + ndim]
    return np.frombuffer(payload, dtype, math.prod(shape), out[slot]).reshape(shape)


def _locate(payload: Any, expect: type) -> tuple[_Layout, list[int]] | None:
    """(the layout, where the payload's values lie) when ``payload`` is laid out as ``encode`` writes
    ``expect`` (its version included), else None."""
    layout = _LAYOUTS[expect]
    if layout is None or type(payload) is not bytes or len(payload) > codec.MAX_MESSAGE_BYTES:
        return None
    found = np.empty(layout.slots, dtype=np.int64)
    if not layout_reader.read(np.frombuffer(payload, dtype=np.uint8), layout.program, found, codec.MAX_ARRAY_ELEMENTS):
        return None
    out = found.tolist()
    return (layout, out) if out[layout.version] == FORMAT_VERSION else None  # else the general decoder
    # names the version


def read_by_layout(payload: Any, expect: type) -> bool:
    """Whether ``decode`` reads ``payload`` through the layout reader (else the general decoder reads it):
    its layout is the one ``encode`` writes for ``expect``, whatever its values. For tests and benchmarks."""
    return _locate(payload, expect) is not None


def _read_layout(payload: Any, expect: type, shape: BatchShape | None) -> dict[str, Any] | None:
    """``expect``'s fields read through the layout reader, checked as the general decoder checks them; None
    when ``payload`` is not laid out as ``encode`` writes it (then the general decoder reads it)."""
    if (located := _locate(payload, expect)) is None:
        return None
    layout, out = located
    fields: dict[str, Any] = {}
    for name, label, spec, where in layout.fields:
        if isinstance(spec, Int):
            fields[name] = spec.decode(label, out[where])
        elif isinstance(spec, Array):
            fields[name] = array = _view(payload, out, *where)
            _check_values(label, array, spec.lo, spec.hi)
        else:
            assert shape is not None
            arrays = {f: _view(payload, out, *at) for f, at in where}
            fields[name] = _batch_of(label, arrays, "f16", None, shape)
    return fields
