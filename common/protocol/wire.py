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
version and kind, that exactly the declared keys are present, every type, every dtype against the field's
allow-list, every declared shape against the data length and ``MAX_ARRAY_ELEMENTS`` before an array is built,
finiteness and ranges, the cross-field lengths, and ``TransitionBatch.validate``. Any problem raises
``WireError`` naming the field. Decoded arrays are read-only views into the payload; copy one to write it.

A payload laid out exactly as ``encode`` writes it (no checksum; f16 maps; the kinds whose fields are all
integers, arrays and a batch: ``Transitions``, ``PriorityUpdate``) is read by a compiled layout reader
(``common.protocol.layout``) instead of msgpack's unpacker and the per-array checks of the structure; the
value checks after that are the same functions. Any other payload goes to the general decoder.

The limits are module constants, read at each call, so a process (or a test) may change them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import re
import time
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np

from common.lake.obs import LakeGeometry
from common.protocol import layout as layout_reader
from common.protocol.keys import CHUNK_RE as _CHUNK_RE  # a run or host name: one key chunk
from common.protocol.transition import MapRows, TransitionBatch, finite_within, row_run, unit_f16

FORMAT_VERSION = 3  # 2: safe-heading masks and a demonstration flag; 3: a batch sends each distinct map once

# Why a responder refuses a query (``transport.Refusal(code)``; the querier's ``QueryError.code``).
REFUSAL_NOT_READY = "not-ready"  # a replay table below its share of min_fill
REFUSAL_RATE_LIMITED = "rate-limited"  # the rate limiter: the actors lag behind the learner
REFUSAL_BAD_REQUEST = "bad-request"  # the query's payload was refused (and counted)
REFUSALS = (REFUSAL_NOT_READY, REFUSAL_RATE_LIMITED, REFUSAL_BAD_REQUEST)

# Size limits, checked before anything is allocated. A 64-transition batch of the 58x38 lake is ~215 KB;
# the limits leave room for the network weights and a few-thousand-transition sample.
MAX_MESSAGE_BYTES = 128 * 2**20
MAX_ARRAY_ELEMENTS = 64 * 2**20  # per array, and in total over the weights
MAX_STR_LEN = 256  # any msgpack string, map keys included
MAX_LIST_LEN = 64  # any msgpack list (only shapes are lists)
MAX_MAP_LEN = 1024  # any msgpack map: weight tensors, status values
MAX_NDIM = 8
MAX_BATCH = 65536  # transitions in one message, and the largest sample request

UNCERTAINTY_CODECS = ("f16", "u8")
U8_LEVELS = 255

_ARRAY_KEYS = frozenset(("dtype", "shape", "data"))
_UNCERTAINTY_FIELDS = ("uncertainty", "next_uncertainty")
ROWS = "uncertainty_rows"  # a batch's distinct uncertainty maps on the wire
_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.:\-]{0,127}")  # weight and status-value names
_ROLE_RE = re.compile(r"[a-z][a-z0-9_]{0,31}")
_NETWORK_RE = re.compile(r"[A-Za-z0-9_.:\-]{1,64}")
_SIGNATURE_RE = re.compile(r"[0-9a-f]{16}")
MAX_JOIN_ROLES = 256  # actors, or shards, one host may ask for in a JoinRequest

log = logging.getLogger(__name__)
_Buffers = list[memoryview | bytes]  # the arrays' raw bytes, in checksum order


class WireError(ValueError):
    """A message that cannot be decoded or encoded. ``field`` names where (``kind.field[.sub]``)."""

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f"{field}: {problem}")
        self.field = field
        self.problem = problem


def _short(value: Any, limit: int = 40) -> str:
    """A bounded repr for error messages (the value may come from anyone)."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ----------------------------------------------------------------------------------------------------------
# Field specifications: how one field travels and what a decoder accepts.


@dataclass(frozen=True)
class Int:
    """An integer in ``[lo, hi]`` (bool is not an integer here)."""

    lo: int = 0
    hi: int = 2**63 - 1

    def encode(self, name: str, value: Any) -> int:
        return int(value)

    def decode(self, name: str, value: Any) -> int:
        if type(value) is not int:
            raise WireError(name, f"expected an integer, got {type(value).__name__}")
        if not self.lo <= value <= self.hi:
            raise WireError(name, f"must lie in [{self.lo}, {self.hi}], got {value}")
        return value


@dataclass(frozen=True)
class Float:
    """A finite number in ``[lo, hi]``."""

    lo: float = -math.inf
    hi: float = math.inf

    def encode(self, name: str, value: Any) -> float:
        return float(value)

    def decode(self, name: str, value: Any) -> float:
        if type(value) not in (float, int):
            raise WireError(name, f"expected a number, got {type(value).__name__}")
        value = float(value)
        if not math.isfinite(value):
            raise WireError(name, f"must be finite, got {value}")
        if not self.lo <= value <= self.hi:
            raise WireError(name, f"must lie in [{self.lo}, {self.hi}], got {value}")
        return value


@dataclass(frozen=True)
class Str:
    """A string matching ``pattern`` in full."""

    pattern: re.Pattern[str]

    def encode(self, name: str, value: Any) -> str:
        return str(value)

    def decode(self, name: str, value: Any) -> str:
        if type(value) is not str:
            raise WireError(name, f"expected a string, got {type(value).__name__}")
        if not self.pattern.fullmatch(value):
            raise WireError(name, f"must match {self.pattern.pattern}, got {_short(value)}")
        return value


@dataclass(frozen=True)
class Array:
    """A numpy array: dtype from ``dtypes`` (the first is what ``encode`` casts other dtypes to), ``ndim``
    dimensions (None: any up to ``MAX_NDIM``), values finite (float dtypes) and within ``[lo, hi]``."""

    dtypes: tuple[str, ...]
    ndim: int | None = 1
    lo: float | None = None
    hi: float | None = None

    def encode(self, name: str, value: Any, crc: _Buffers) -> dict[str, Any]:
        array = np.asarray(value)
        if array.dtype.newbyteorder("<").str not in self.dtypes:
            array = array.astype(self.dtypes[0])
        return _encode_array(array, crc)

    def decode(self, name: str, value: Any, crc: _Buffers) -> np.ndarray:
        array = _decode_array(name, value, self.dtypes, self.ndim, crc)
        _check_values(name, array, self.lo, self.hi)
        return array


@dataclass(frozen=True)
class Batch:
    """A ``TransitionBatch`` (see the module docstring); checked against the decoder's ``BatchShape``.
    ``share_rows``: the encoder looks for equal uncertainty maps and sends each once (an actor's message,
    where a step's boats share their lake's map and a step's next map is the following step's map); without
    it every map gets a row of its own (a sample, where maps rarely repeat). The layout is the same."""

    share_rows: bool = False


@dataclass(frozen=True)
class ArrayMap:
    """``name -> array`` with float dtypes from ``dtypes``, at least one entry, finite values."""

    dtypes: tuple[str, ...]


@dataclass(frozen=True)
class NumberMap:
    """``name -> int | float``, finite values."""


Spec = Int | Float | Str | Array | Batch | ArrayMap | NumberMap


# A u8 scale <= 1/255 keeps 255 * scale <= 1, inside the uncertainty's range.
_U8_SCALE = Float(lo=0.0, hi=1.0 / U8_LEVELS)


def _spec(spec: Spec) -> Any:
    """A dataclass field carrying its wire specification."""
    return field(metadata={"wire": spec})


# ----------------------------------------------------------------------------------------------------------
# Arrays.


def _encode_array(array: np.ndarray, crc: _Buffers) -> dict[str, Any]:
    little = array.dtype.newbyteorder("<")
    if array.dtype != little or not array.flags.c_contiguous:
        array = np.ascontiguousarray(array, dtype=little).reshape(array.shape)
    # A byte view, not a copy: msgpack copies it once into the message.
    raw: memoryview | bytes = memoryview(array).cast("B") if array.size and array.ndim else array.tobytes()
    crc.append(raw)
    return {"dtype": little.str, "shape": list(array.shape), "data": raw}


_ITEMSIZE = {np.dtype(t).str: np.dtype(t).itemsize for t in ("<f2", "<f4", "<f8", "<i8", "<i4", "<i2", "|u1")}


def _decode_array(
    name: str, value: Any, dtypes: tuple[str, ...], ndim: int | None, crc: _Buffers
) -> np.ndarray:
    """Check an encoded array and return a read-only view of its bytes; nothing is allocated before the
    declared shape has been checked against the limits and the data length."""
    if type(value) is not dict:
        raise WireError(name, f"expected an array map, got {type(value).__name__}")
    if value.keys() != _ARRAY_KEYS:
        missing = sorted(_ARRAY_KEYS - value.keys())
        extra = sorted(map(_short, value.keys() - _ARRAY_KEYS))
        raise WireError(name, f"array map keys: missing {missing}, unknown {extra}")
    dtype, shape, data = value["dtype"], value["shape"], value["data"]
    if type(dtype) is not str or dtype not in dtypes:
        raise WireError(name, f"dtype must be one of {list(dtypes)}, got {_short(dtype)}")
    if type(shape) is not list:
        raise WireError(name, f"shape must be a list of integers >= 0, got {_short(shape)}")
    for d in shape:  # a loop, not all(<generator>): this runs for every array of every message
        if type(d) is not int or d < 0:
            raise WireError(name, f"shape must be a list of integers >= 0, got {_short(shape)}")
    if (ndim is not None and len(shape) != ndim) or len(shape) > MAX_NDIM:
        raise WireError(name, f"expected {ndim if ndim is not None else f'<= {MAX_NDIM}'} dimensions, "
                        f"got shape {shape}")
    count = math.prod(shape)  # Python ints: a huge declared shape cannot overflow
    if count > MAX_ARRAY_ELEMENTS:
        raise WireError(name, f"{count} elements exceed the limit of {MAX_ARRAY_ELEMENTS}")
    if type(data) is not bytes:
        raise WireError(name, f"data must be bytes, got {type(data).__name__}")
    itemsize = _ITEMSIZE.get(dtype) or np.dtype(dtype).itemsize
    if len(data) != count * itemsize:
        raise WireError(name, f"shape {shape} of {dtype} needs {count * itemsize} bytes, got {len(data)}")
    crc.append(data)
    array = np.frombuffer(data, dtype=dtype)
    return array if len(shape) == 1 else array.reshape(shape)  # 1-D: frombuffer's shape is the one checked


def _check_values(name: str, array: np.ndarray, lo: float | None, hi: float | None) -> None:
    if not array.size:
        return
    if array.dtype.kind == "f" and array.dtype.itemsize >= 4 and finite_within(array, lo, hi):
        return  # the common case in one pass; a problem is named by the numpy checks below
    if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
        raise WireError(name, "contains NaN or infinite values")
    if lo is not None and array.min() < lo:
        raise WireError(name, f"values must be >= {lo}, got {array.min()}")
    if hi is not None and array.max() > hi:
        raise WireError(name, f"values must be <= {hi}, got {array.max()}")


# ----------------------------------------------------------------------------------------------------------
# Transition batches.


@dataclass(frozen=True)
class BatchShape:
    """What a decoder checks a ``TransitionBatch`` against: ``n_water`` cells, ``n_agents`` boats and (when
    given) the ``(H, W)`` grid the cells must lie on."""

    n_water: int
    n_agents: int
    grid_shape: tuple[int, int] | None = None

    @classmethod
    def of(cls, geometry: LakeGeometry, n_agents: int) -> BatchShape:
        return cls(geometry.n_water, n_agents, geometry.shape)


_BATCH_NDIM = {"cells": 3, "next_cells": 3, ROWS: 2}
_ROW_INDEX = {"uncertainty": "uncertainty_row", "next_uncertainty": "next_uncertainty_row"}
_ROW_DTYPE = "<i4"


_BATCH_DTYPES = {name: np.dtype(t).newbyteorder("<").str for name, t in TransitionBatch.DTYPES.items()}


def _batch_dtype(name: str) -> str:
    return _BATCH_DTYPES[name]


def wire_batch_fields() -> list[str]:
    """The arrays of a batch on the wire, in checksum order: ``TransitionBatch``'s fields with each
    uncertainty map replaced by its row index, the rows themselves first."""
    out = []
    for f in TransitionBatch.field_names():
        if f == "uncertainty":
            out.append(ROWS)
        out.append(_ROW_INDEX.get(f, f))
    return out


def _encode_batch(name: str, batch: TransitionBatch, codec: str, share: bool, crc: _Buffers) -> dict[str, Any]:
    if not isinstance(batch, TransitionBatch):
        raise WireError(name, f"expected a TransitionBatch, got {type(batch).__name__}")
    if codec not in UNCERTAINTY_CODECS:
        raise WireError(f"{name}.uncertainty_codec", _codec_problem(codec))
    out: dict[str, Any] = {"uncertainty_codec": codec}
    arrays = {f: getattr(batch, f) for f in TransitionBatch.field_names()}
    for f, array in arrays.items():
        if not isinstance(array, np.ndarray) or array.dtype != TransitionBatch.DTYPES[f]:
            raise WireError(f"{name}.{f}", f"expected a {np.dtype(TransitionBatch.DTYPES[f])} array, "
                            f"got {getattr(array, 'dtype', type(array).__name__)}")
    if codec == "u8":
        for f in _UNCERTAINTY_FIELDS:  # quantising would hide bad values from the receiver's checks
            if not unit_f16(arrays[f]):
                raise WireError(f"{name}.{f}", "the u8 codec needs finite values in [0, 1]")
    n = len(arrays["uncertainty"])
    if arrays["next_uncertainty"].shape[1:] != arrays["uncertainty"].shape[1:]:
        raise WireError(f"{name}.next_uncertainty", f"expected shape (N, {arrays['uncertainty'].shape[1]}), "
                        f"got {arrays['next_uncertainty'].shape}")
    if share:  # equal maps once each, in the order a replay store keeps them (``TransitionBatch.maps``)
        maps = TransitionBatch(**arrays).maps()
        rows, u, nu = maps.rows, maps.uncertainty_row, maps.next_uncertainty_row
    else:  # every map its own row, the maps then the next maps: each a run of rows, so decoded as a view
        rows = np.concatenate([arrays["uncertainty"], arrays["next_uncertainty"]])
        u, nu = np.arange(n, dtype=np.int32), np.arange(n, 2 * n, dtype=np.int32)
    wired: dict[str, np.ndarray] = {ROWS: rows, "uncertainty_row": u, "next_uncertainty_row": nu}
    if codec == "u8":
        out["uncertainty_scale"], wired[ROWS] = _quantize(rows)
    for f in wire_batch_fields():
        out[f] = _encode_array(wired[f] if f in wired else arrays[f], crc)
    return out


# float16 arithmetic is slow in numpy, so the u8 codec works on float16 bit patterns: for values in [0, 1]
# the patterns 0x0000..0x3C00 sort like the values (and -0.0, 0x8000, is 0).
_F16_ONE_BITS = 0x3C00
_F16_VALUES = np.arange(_F16_ONE_BITS + 1, dtype=np.uint16).view(np.float16).astype(np.float64)


def _quantize(rows: np.ndarray) -> tuple[float, np.ndarray]:
    """float16 uncertainty rows in [0, 1] (the caller checked them: quantising would hide bad values) ->
    (scale, uint8 rows) with ``value ~= q * scale``, one scale for all rows."""
    bits = rows.view(np.uint16) & np.uint16(0x7FFF)
    peak_bits = int(bits.max()) if bits.size else 0
    scale = float(_F16_VALUES[peak_bits]) / U8_LEVELS if peak_bits else 1.0 / U8_LEVELS
    table = np.minimum(np.rint(_F16_VALUES / scale), U8_LEVELS).astype(np.uint8)
    return scale, np.take(table, bits)


def _expand(quantized: np.ndarray, scale: float) -> np.ndarray:
    """uint8 -> float16 ``min(q * scale, 1)``, by table."""
    table = np.minimum(np.arange(U8_LEVELS + 1) * scale, 1.0).astype(np.float16)
    return np.take(table, quantized)


def _codec_problem(codec: Any) -> str:
    return f"must be one of {UNCERTAINTY_CODECS}, got {_short(codec)}"


def _batch_arrays(codec: str) -> tuple[tuple[str, tuple[str, ...], int], ...]:
    """(wire field, accepted dtypes, ndim) of a batch's arrays under ``codec``, in checksum order."""
    out = []
    for f in wire_batch_fields():
        if f == ROWS:
            dtype = "|u1" if codec == "u8" else _batch_dtype("uncertainty")
        elif f in _ROW_INDEX.values():
            dtype = _ROW_DTYPE
        else:
            dtype = _batch_dtype(f)
        out.append((f, (dtype,), _BATCH_NDIM.get(f, 1)))
    return tuple(out)


# worked out once: a shard decodes every message against them
_BATCH_ARRAYS = {codec: _batch_arrays(codec) for codec in UNCERTAINTY_CODECS}
_BATCH_KEYS = {codec: {"uncertainty_codec", *wire_batch_fields(), *(("uncertainty_scale",) if codec == "u8" else ())}
               for codec in UNCERTAINTY_CODECS}


def _decode_batch(name: str, value: Any, shape: BatchShape, crc: _Buffers) -> TransitionBatch:
    if type(value) is not dict:
        raise WireError(name, f"expected a batch map, got {type(value).__name__}")
    codec = value.get("uncertainty_codec")
    if type(codec) is not str or codec not in UNCERTAINTY_CODECS:
        raise WireError(f"{name}.uncertainty_codec", _codec_problem(codec))
    _check_keys(name, value, _BATCH_KEYS[codec])
    arrays: dict[str, np.ndarray] = {}
    for f, dtypes, ndim in _BATCH_ARRAYS[codec]:
        arrays[f] = _decode_array(f"{name}.{f}", value[f], dtypes, ndim, crc)
    return _batch_of(name, arrays, codec, value.get("uncertainty_scale"), shape)


def _batch_of(name: str, arrays: dict[str, np.ndarray], codec: str, scale: Any, shape: BatchShape) -> TransitionBatch:
    """The checks of a batch once its arrays are read (dtypes, ndims and byte lengths checked): the rows'
    shape and values, the u8 codec's ``scale`` as sent, the row indices, ``TransitionBatch.validate``.
    Both readers of a message end here (the general decoder and the layout reader, ``_read_layout``)."""
    rows = arrays.pop(ROWS)
    if rows.shape[1:] != (shape.n_water,):  # checked before anything is expanded, which allocates
        raise WireError(f"{name}.{ROWS}", f"expected shape (R, {shape.n_water}), got {rows.shape}")
    n = len(arrays["action"])
    if n * shape.n_water > MAX_ARRAY_ELEMENTS:  # a few rows must not unfold into a huge batch
        raise WireError(name, f"{n} transitions of {shape.n_water} cells exceed MAX_ARRAY_ELEMENTS")
    if codec == "u8":
        scale = _U8_SCALE.decode(f"{name}.uncertainty_scale", scale)
        if scale <= 0.0:
            raise WireError(f"{name}.uncertainty_scale", "must be > 0")
        rows = _expand(rows, scale)
    elif not unit_f16(rows):
        raise WireError(f"{name}.{ROWS}", "values must be finite and lie in [0, 1]")
    indices = {}
    for f, index_name in _ROW_INDEX.items():
        index = indices[f] = arrays.pop(index_name)
        if index.shape != (n,):
            raise WireError(f"{name}.{index_name}", f"expected shape ({n},), got {index.shape}")
        run = row_run(index, len(rows)) if n else 0  # -1: out of range; else where a run 0, 1, ... starts
        if run == -1:
            raise WireError(f"{name}.{index_name}", f"row indices must lie in [0, {len(rows)})")
        if run >= 0:
            arrays[f] = rows[run:run + n]  # rows in order (a sample's maps, unshared): a view, no copy
    # the rows as received go with the batch: a replay store keeps them as they are, once each; a map that
    # is not a view of them is gathered when first read (a shard never reads it)
    batch = TransitionBatch.from_rows(MapRows(rows, indices["uncertainty"], indices["next_uncertainty"]), **arrays)
    try:
        batch.validate(shape.n_water, shape.n_agents, shape.grid_shape, maps_checked=True)  # the rows were
    except ValueError as err:
        bad = str(err).split(":", 1)
        raise WireError(f"{name}.{bad[0]}", bad[1].strip() if len(bad) > 1 else str(err)) from None
    return batch


# ----------------------------------------------------------------------------------------------------------
# Maps.


def _encode_array_map(name: str, spec: ArrayMap, value: Mapping[str, np.ndarray], crc: _Buffers) -> dict:
    tensor = Array(spec.dtypes, ndim=None)
    return {key: tensor.encode(f"{name}.{key}", value[key], crc) for key in sorted(value)}


def _decode_array_map(name: str, spec: ArrayMap, value: Any, crc: list) -> dict[str, np.ndarray]:
    if type(value) is not dict or not value:
        raise WireError(name, f"expected a non-empty map of arrays, got {_short(value)}")
    for key in value:  # before sorting: msgpack lets bytes keys through, and str and bytes do not sort
        if type(key) is not str or not _NAME_RE.fullmatch(key):
            raise WireError(name, f"bad array name {_short(key)}")
    out: dict[str, np.ndarray] = {}
    total = 0
    for key in sorted(value):
        out[key] = Array(spec.dtypes, ndim=None).decode(f"{name}.{key}", value[key], crc)
        total += out[key].size
        if total > MAX_ARRAY_ELEMENTS:
            raise WireError(name, f"more than {MAX_ARRAY_ELEMENTS} elements in all")
    return out


def _decode_number_map(name: str, value: Any) -> dict[str, int | float]:
    if type(value) is not dict:
        raise WireError(name, f"expected a map of numbers, got {type(value).__name__}")
    out: dict[str, int | float] = {}
    for key, number in value.items():
        if type(key) is not str or not _NAME_RE.fullmatch(key):  # msgpack lets bytes keys through
            raise WireError(name, f"bad value name {_short(key)}")
        if type(number) is int:
            out[key] = number
        elif type(number) is float and math.isfinite(number):
            out[key] = number
        else:
            raise WireError(f"{name}.{key}", f"expected a finite number, got {_short(number)}")
    return out


def _check_keys(name: str, value: dict, expected: set[str], optional: tuple[str, ...] = ()) -> None:
    missing = sorted(expected - value.keys())
    if missing:
        raise WireError(f"{name}.{missing[0]}", "missing")
    unknown = value.keys() - expected - set(optional)
    if unknown:
        raise WireError(name, f"unknown keys {_short(sorted(map(str, unknown)))}")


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
    batch_size: int = _spec(Int(lo=1, hi=MAX_BATCH))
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


_KINDS = (Transitions, SampleRequest, SampleReply, PriorityUpdate, Weights, WeightsVersion, Status, JoinRequest,
          JoinReply)
Message = (Transitions | SampleRequest | SampleReply | PriorityUpdate | Weights | WeightsVersion | Status | JoinRequest
           | JoinReply)
MESSAGE_TYPES: dict[str, type] = {cls.KIND: cls for cls in _KINDS}
M = TypeVar("M", Transitions, SampleRequest, SampleReply, PriorityUpdate, Weights, WeightsVersion, Status,
            JoinRequest, JoinReply)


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
    if len(payload) > MAX_MESSAGE_BYTES:
        raise WireError(kind, f"{len(payload)} bytes exceed MAX_MESSAGE_BYTES={MAX_MESSAGE_BYTES}")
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
    if len(payload) > MAX_MESSAGE_BYTES:
        raise WireError("message", f"{len(payload)} bytes exceed MAX_MESSAGE_BYTES={MAX_MESSAGE_BYTES}")
    try:
        value = msgpack.unpackb(
            payload, raw=False, strict_map_key=True, use_list=True, max_bin_len=MAX_MESSAGE_BYTES,
            max_str_len=MAX_STR_LEN, max_array_len=MAX_LIST_LEN, max_map_len=MAX_MAP_LEN, max_ext_len=0,
        )
    except (ValueError, TypeError, msgpack.UnpackException) as err:  # every msgpack error is one of these
        problem = f"not valid msgpack ({type(err).__name__}: {_short(str(err), 80)})"
        raise WireError("message", problem) from None
    if type(value) is not dict:
        raise WireError("message", f"expected a map, got {type(value).__name__}")
    version = value.get("v")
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
    if lengths and next(iter(lengths.values())) > MAX_BATCH:
        raise WireError(kind, f"more than MAX_BATCH={MAX_BATCH} transitions")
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
    if layout is None or type(payload) is not bytes or len(payload) > MAX_MESSAGE_BYTES:
        return None
    found = np.empty(layout.slots, dtype=np.int64)
    if not layout_reader.read(np.frombuffer(payload, dtype=np.uint8), layout.program, found, MAX_ARRAY_ELEMENTS):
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


# ----------------------------------------------------------------------------------------------------------
# Counting what gets dropped.


class BadInputCounter:
    """Counts rejected inputs per reason and logs at most one line per reason per ``period_s``.

    Use: ``except WireError as err: bad.reject(err)``; the reason is the error's field (the problem varies
    with the input, the field does not). At most ``max_reasons`` distinct reasons are kept; the rest are
    counted as ``"other"``. ``counts`` (reason -> rejects) is meant for the process's status report.
    """

    def __init__(
        self,
        source: str,
        logger: logging.Logger | None = None,
        period_s: float = 10.0,
        max_reasons: int = 64,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.source = source
        self.logger = logger or log
        self.period_s = period_s
        self.max_reasons = max_reasons
        self.clock = clock
        self.counts: dict[str, int] = {}
        self._since_log: dict[str, int] = {}
        self._last_log: dict[str, float] = {}

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def reject(self, error: BaseException | str) -> bool:
        """Count one rejected input; returns whether a log line was written."""
        if isinstance(error, WireError):
            reason = error.field
        elif isinstance(error, BaseException):
            reason = type(error).__name__
        else:
            reason = str(error)
        if reason not in self.counts and len(self.counts) >= self.max_reasons:
            reason = "other"
        self.counts[reason] = self.counts.get(reason, 0) + 1
        self._since_log[reason] = self._since_log.get(reason, 0) + 1
        now = self.clock()
        last = self._last_log.get(reason)
        if last is not None and now - last < self.period_s:
            return False
        self.logger.warning(
            "%s: dropped %d bad input(s) since the last line (%s); %d for this reason so far",
            self.source, self._since_log[reason], _short(str(error), 200), self.counts[reason],
        )
        self._last_log[reason] = now
        self._since_log[reason] = 0
        return True
