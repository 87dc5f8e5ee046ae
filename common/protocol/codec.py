"""The wire format's parts: the field specifications a message declares (``Int``, ``Float``, ``Str``, ``Array``,
``Batch``, ``ArrayMap``, ``NumberMap``), the codecs of an array, of a ``TransitionBatch`` (its distinct maps as
rows, float16 or uint8 with one scale) and of the maps of arrays and numbers, with the checks a decoder makes,
and the size limits. ``common.protocol.wire`` builds the messages from them.

The limits are module constants of this module, read at each call, so a process (or a test) may change them
(``monkeypatch.setattr(codec, "MAX_MESSAGE_BYTES", ...)``).
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.lake.obs import LakeGeometry
from common.protocol.transition import MapRows, TransitionBatch, finite_within, row_run, unit_f16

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
