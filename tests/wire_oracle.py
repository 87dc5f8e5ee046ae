"""The wire format's rules stated a second time, independently of ``common.protocol.wire``: the fuzz oracle.

Written from the format's documentation (the module docstring of ``common.protocol.wire``, its message
tables, and ``common.protocol.transition``), not from the decoder's code, and in the plainest way: msgpack
without limits, then every rule checked by hand on the Python values. Slow and obvious on purpose. Only the
limits and the version (numbers the format publishes) are read from the module.

``broken_rule(kind, payload, shape)`` returns the first rule ``payload`` breaks for a message of ``kind``, as
``(rule, None)``, or ``(None, message)`` where ``message`` is the payload as plain values (arrays as numpy)
for a payload a decoder must accept. The fuzz tests hold the decoder to it in both directions.
"""

from __future__ import annotations

import math
import re
import zlib
from typing import Any

import msgpack
import numpy as np

from common.protocol import codec as codecs
from common.protocol import wire

# Names as the documentation states them.
NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.:\-]{0,127}")  # status-value and weight names
ROLE = re.compile(r"[a-z][a-z0-9_]{0,31}")
NETWORK = re.compile(r"[A-Za-z0-9_.:\-]{1,64}")
SIGNATURE = re.compile(r"[0-9a-f]{16}")
CHUNK = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}")  # a run or host name: one key chunk
JOIN_MAX = 256  # actor or shard ids one join may ask for
HEADINGS = 8
INT_MAX = 2**63 - 1
ITEMSIZE = {"<f2": 2, "<f4": 4, "<f8": 8, "<i2": 2, "<i4": 4, "<i8": 8, "|u1": 1}

# A batch's arrays on the wire, in the order the checksum chains them: (name, dtype, dimensions). The maps
# travel once each in uncertainty_rows; each transition names its two rows.
BATCH = (("uncertainty_rows", "<f2", 2), ("uncertainty_row", "<i4", 1), ("cells", "<i2", 3), ("agent", "<i2", 1),
         ("action", "|u1", 1), ("reward", "<f4", 1), ("next_uncertainty_row", "<i4", 1), ("next_cells", "<i2", 3),
         ("discount", "<f4", 1), ("safe", "|u1", 1), ("next_safe", "|u1", 1), ("demo", "|u1", 1))
ROW_INDICES = ("uncertainty_row", "next_uncertainty_row")


class BrokenRuleError(Exception):
    def __init__(self, rule: str) -> None:
        super().__init__(rule)
        self.rule = rule


def _need(condition: bool, rule: str) -> None:
    if not condition:
        raise BrokenRuleError(rule)


def _is_int(value: Any) -> bool:
    return type(value) is int  # bool is not an integer on the wire


def _walk(value: Any) -> None:
    """msgpack's structure limits and string keys, on every value of the message."""
    if isinstance(value, msgpack.ExtType):
        raise BrokenRuleError("no extension types")
    if isinstance(value, str):
        _need(len(value) <= codecs.MAX_STR_LEN, "strings at most MAX_STR_LEN")
    elif isinstance(value, list):
        _need(len(value) <= codecs.MAX_LIST_LEN, "lists at most MAX_LIST_LEN")
        for item in value:
            _walk(item)
    elif isinstance(value, dict):
        _need(len(value) <= codecs.MAX_MAP_LEN, "maps at most MAX_MAP_LEN")
        for key, item in value.items():
            _need(type(key) is str, "map keys are strings")
            _walk(key)
            _walk(item)


def integer(value: Any, field: str, lo: int = 0, hi: int = INT_MAX) -> int:
    _need(_is_int(value), f"{field}: an integer")
    _need(lo <= value <= hi, f"{field}: an integer in [{lo}, {hi}]")
    return value


def number(value: Any, field: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    _need(type(value) in (int, float), f"{field}: a number")
    _need(math.isfinite(float(value)), f"{field}: finite")
    _need(lo <= float(value) <= hi, f"{field}: a number in [{lo}, {hi}]")
    return float(value)


def text(value: Any, field: str, pattern: re.Pattern[str]) -> str:
    _need(type(value) is str and pattern.fullmatch(value) is not None, f"{field}: matches {pattern.pattern}")
    return value


def array(value: Any, field: str, dtype: str, ndim: int, crc: list[bytes]) -> np.ndarray:
    _need(type(value) is dict and set(value) == {"dtype", "shape", "data"}, f"{field}: an array map")
    _need(value["dtype"] == dtype, f"{field}: dtype {dtype}")
    shape = value["shape"]
    _need(type(shape) is list and len(shape) == ndim and all(_is_int(d) and d >= 0 for d in shape),
          f"{field}: a shape of {ndim} sizes >= 0")
    count = 1
    for d in shape:
        count *= d
    _need(count <= codecs.MAX_ARRAY_ELEMENTS, f"{field}: at most MAX_ARRAY_ELEMENTS")
    _need(type(value["data"]) is bytes and len(value["data"]) == count * ITEMSIZE[dtype],
          f"{field}: data of the declared size")
    crc.append(value["data"])
    return np.frombuffer(value["data"], dtype=dtype).reshape(shape)


def _finite(values: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(values.astype(np.float64))))


def batch(value: Any, field: str, shape: wire.BatchShape, crc: list[bytes]) -> dict[str, np.ndarray]:
    _need(type(value) is dict, f"{field}: a map")
    codec = value.get("uncertainty_codec")
    _need(codec in ("f16", "u8") and type(codec) is str, f"{field}.uncertainty_codec: f16 or u8")
    keys = {"uncertainty_codec", *(name for name, _, _ in BATCH)} | ({"uncertainty_scale"} if codec == "u8" else set())
    _need(set(value) == keys, f"{field}: exactly the batch's keys")
    out: dict[str, np.ndarray] = {}
    for name, dtype, ndim in BATCH:
        quantised = codec == "u8" and name == "uncertainty_rows"
        out[name] = array(value[name], f"{field}.{name}", "|u1" if quantised else dtype, ndim, crc)
    rows = out["uncertainty_rows"]
    _need(rows.shape[1] == shape.n_water, f"{field}.uncertainty_rows: n_water columns")
    n = len(out["action"])
    _need(n * shape.n_water <= codecs.MAX_ARRAY_ELEMENTS, f"{field}: the unfolded maps at most MAX_ARRAY_ELEMENTS")
    if codec == "u8":
        scale = number(value["uncertainty_scale"], f"{field}.uncertainty_scale", 0.0, 1.0 / 255)
        _need(scale > 0, f"{field}.uncertainty_scale: > 0")
        rows = np.minimum(rows.astype(np.float64) * scale, 1.0)  # q * scale, capped at 1: always in [0, 1]
    values = rows.astype(np.float64)
    _need(_finite(values) and bool(np.all((values >= 0) & (values <= 1))), f"{field}.uncertainty_rows: in [0, 1]")
    for name, _, _ in BATCH:
        want = {"cells": (n, shape.n_agents, 2), "next_cells": (n, shape.n_agents, 2)}.get(name, (n,))
        if name != "uncertainty_rows":
            _need(out[name].shape == want, f"{field}.{name}: shape {want}")
    for name in ROW_INDICES:
        index = out[name].astype(np.int64)
        _need(bool(np.all((index >= 0) & (index < len(rows)))), f"{field}.{name}: a row that was sent")
    for name in ("reward", "discount"):
        _need(_finite(out[name]), f"{field}.{name}: finite")
    _need(bool(np.all((out["discount"] >= 0) & (out["discount"] <= 1))), f"{field}.discount: in [0, 1]")
    _need(bool(np.all(out["action"] < HEADINGS)), f"{field}.action: a heading < {HEADINGS}")
    _need(bool(np.all((out["agent"] >= 0) & (out["agent"] < shape.n_agents))), f"{field}.agent: a boat")
    _need(bool(np.all(out["demo"] <= 1)), f"{field}.demo: 0 or 1")
    if shape.grid_shape is not None:
        rows, cols = shape.grid_shape
        for name in ("cells", "next_cells"):
            cells = out[name].astype(np.int64)
            _need(bool(np.all((cells[..., 0] >= 0) & (cells[..., 0] < rows) & (cells[..., 1] >= 0)
                              & (cells[..., 1] < cols))), f"{field}.{name}: on the grid")
    return out


def _fields(kind: str, value: dict, shape: wire.BatchShape | None, crc: list[bytes]) -> dict[str, Any]:
    """Each kind's fields, as its table in the documentation lists them."""
    if kind == "transitions":
        out = {"actor_id": integer(value["actor_id"], "actor_id"), "seq": integer(value["seq"], "seq"),
               "weights_version": integer(value["weights_version"], "weights_version"),
               "priorities": array(value["priorities"], "priorities", "<f4", 1, crc)}
        _need(_finite(out["priorities"]) and bool(np.all(out["priorities"] >= 0)), "priorities: finite, >= 0")
        assert shape is not None
        out["batch"] = batch(value["batch"], "batch", shape, crc)
        _need(len(out["priorities"]) == len(out["batch"]["action"]), "one priority per transition")
        _need(len(out["priorities"]) <= codecs.MAX_BATCH, "at most MAX_BATCH transitions")
        return out
    if kind == "priority_update":
        ids = array(value["ids"], "ids", "<i8", 1, crc)
        priorities = array(value["priorities"], "priorities", "<f8", 1, crc)
        _need(bool(np.all(ids >= 0)), "ids: >= 0")
        _need(_finite(priorities) and bool(np.all(priorities >= 0)), "priorities: finite, >= 0")
        _need(len(ids) == len(priorities), "one priority per id")
        _need(len(ids) <= codecs.MAX_BATCH, "at most MAX_BATCH ids")
        return {"ids": ids, "priorities": priorities}
    if kind == "sample_request":
        return {"request_id": integer(value["request_id"], "request_id"),
                "batch_size": integer(value["batch_size"], "batch_size", 1, codecs.MAX_BATCH),
                "beta": number(value["beta"], "beta", 0.0, 1.0)}
    if kind == "status":
        values = value["values"]
        _need(type(values) is dict, "values: a map")
        for key, item in values.items():
            _need(NAME.fullmatch(key) is not None, "values: names match the name pattern")
            _need(_is_int(item) or (type(item) is float and math.isfinite(item)), "values: finite numbers")
        return {"role": text(value["role"], "role", ROLE), "id": integer(value["id"], "id"), "values": values}
    if kind == "flow_signal":
        return {"shard": integer(value["shard"], "shard"), "accepting": integer(value["accepting"], "accepting", 0, 1),
                "queue": integer(value["queue"], "queue")}
    if kind == "episode_report":
        out = {}
        for name in ("actor", "lake", "length", "collisions", "weights_version", "env_steps"):
            out[name] = integer(value[name], name)
        for name in ("reward", "final_uncertainty", "final_water_uncertainty"):
            out[name] = number(value[name], name)
        out["distance"] = number(value["distance"], "distance", 0.0)
        return out
    if kind == "stop":
        return {"by": text(value["by"], "by", ROLE)}
    if kind == "weights_version":
        return {"version": integer(value["version"], "version"), "network": text(value["network"], "network", NETWORK),
                "signature": text(value["signature"], "signature", SIGNATURE)}
    if kind == "join_request":
        return {"host": text(value["host"], "host", CHUNK), "actors": integer(value["actors"], "actors", 0, JOIN_MAX),
                "shards": integer(value["shards"], "shards", 0, JOIN_MAX)}
    if kind == "join_reply":
        out = {"run": text(value["run"], "run", CHUNK), "config": array(value["config"], "config", "|u1", 1, crc)}
        for name in ("first_actor", "actors_total", "first_shard"):
            out[name] = integer(value[name], name)
        for name in ("actors", "shards"):
            out[name] = integer(value[name], name, 0, JOIN_MAX)
        return out
    raise ValueError(f"the oracle does not know kind {kind!r}")


KEYS = {"transitions": ("actor_id", "seq", "weights_version", "priorities", "batch"),
        "priority_update": ("ids", "priorities"), "sample_request": ("request_id", "batch_size", "beta"),
        "status": ("role", "id", "values"), "flow_signal": ("shard", "accepting", "queue"),
        "episode_report": ("actor", "lake", "reward", "length", "final_uncertainty", "final_water_uncertainty",
                           "collisions", "distance", "weights_version", "env_steps"),
        "stop": ("by",), "weights_version": ("version", "network", "signature"),
        "join_request": ("host", "actors", "shards"),
        "join_reply": ("run", "config", "first_actor", "actors", "actors_total", "first_shard", "shards")}


def _check(kind: str, payload: bytes, shape: wire.BatchShape | None) -> dict[str, Any]:
    _need(len(payload) <= codecs.MAX_MESSAGE_BYTES, "at most MAX_MESSAGE_BYTES")
    try:
        value = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:  # noqa: BLE001 - whatever msgpack cannot read is not a message
        raise BrokenRuleError("one complete msgpack value") from None
    _walk(value)
    _need(type(value) is dict, "a map")
    version = value.get("v")
    # versions count from 1; an older one is a host of an older lakefleet, refused as such
    _need(not (_is_int(version) and 1 <= version < wire.FORMAT_VERSION), "v: an older lakefleet's format version")
    _need(_is_int(version) and version == wire.FORMAT_VERSION, "v: the format version")
    _need(value.get("kind") == kind, f"kind: {kind}")
    _need(set(value) - {"crc32"} == {"v", "kind", *KEYS[kind]}, "exactly the kind's keys")
    crc: list[bytes] = []
    out = _fields(kind, value, shape, crc)
    if "crc32" in value:
        sent = integer(value["crc32"], "crc32", 0, 2**32 - 1)
        chained = 0
        for data in crc:
            chained = zlib.crc32(data, chained)
        _need(sent == chained, "crc32: the arrays' checksum")
    return out


def broken_rule(kind: str, payload: bytes, shape: wire.BatchShape | None = None) -> tuple[str | None, Any]:
    """``(rule, None)`` for the first rule ``payload`` breaks as a ``kind`` message, ``(None, message)`` if none."""
    try:
        return None, _check(kind, payload, shape)
    except BrokenRuleError as broken:
        return broken.rule, None
