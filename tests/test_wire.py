"""The wire format: every kind round-trips exactly, and every malformed input is refused with a WireError
that names the field."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest

from common.protocol import codec as codecs
from common.protocol import wire
from common.protocol.transition import TransitionBatch
from common.runtime.bad_input import BadInputCounter

N_WATER, N_AGENTS, GRID = 827, 4, (58, 38)
SHAPE = wire.BatchShape(N_WATER, N_AGENTS, GRID)


def make_batch(n: int, seed: int = 0) -> TransitionBatch:
    rng = np.random.default_rng(seed)
    cells = np.stack([rng.integers(0, GRID[0], (n, N_AGENTS)), rng.integers(0, GRID[1], (n, N_AGENTS))], -1)
    return TransitionBatch(
        uncertainty=rng.random((n, N_WATER)).astype(np.float16),
        cells=cells.astype(np.int16),
        agent=rng.integers(0, N_AGENTS, n).astype(np.int16),
        action=rng.integers(0, 8, n).astype(np.uint8),
        reward=rng.standard_normal(n).astype(np.float32),
        next_uncertainty=rng.random((n, N_WATER)).astype(np.float16),
        next_cells=cells[::-1].astype(np.int16),
        discount=np.where(rng.random(n) < 0.1, 0.0, 0.99**3).astype(np.float32),
        safe=rng.integers(0, 256, n).astype(np.uint8),
        next_safe=rng.integers(0, 256, n).astype(np.uint8),
        demo=rng.integers(0, 2, n).astype(np.uint8),
    )


def make_transitions(n: int = 64, seed: int = 0) -> wire.Transitions:
    rng = np.random.default_rng(seed + 1)
    return wire.Transitions(actor_id=3, seq=17, weights_version=42,
                            priorities=rng.random(n).astype(np.float32), batch=make_batch(n, seed))


def make_sample_reply(n: int = 32) -> wire.SampleReply:
    rng = np.random.default_rng(5)
    return wire.SampleReply(request_id=9, shard=1, ids=rng.integers(0, 10**6, n).astype(np.int64),
                            probabilities=rng.random(n) / n, total_priority=123.5, min_priority=0.01,
                            size=50_000, batch=make_batch(n, 2))


def make_weights() -> wire.Weights:
    rng = np.random.default_rng(7)
    arrays = {"conv1.weight": rng.standard_normal((16, 4, 3, 3)).astype(np.float16),
              "conv1.bias": rng.standard_normal(16).astype(np.float32),
              "head.weight": rng.standard_normal((8, 64)).astype(np.float16),
              "scale": np.array(0.5, dtype=np.float32)}
    return wire.Weights.build(version=12, network="qnet-v1", arrays=arrays)


def assert_same_batch(a: TransitionBatch, b: TransitionBatch) -> None:
    for name in TransitionBatch.field_names():
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name


def tamper(payload: bytes, change: Callable[[dict[str, Any]], None]) -> bytes:
    """Unpack, let ``change`` edit the map in place, pack again (to build malformed messages)."""
    value = msgpack.unpackb(payload, raw=False)
    change(value)
    return msgpack.packb(value, use_bin_type=True)


# ---------------------------------------------------------------------------------------------- round trips


def test_transitions_round_trip_is_byte_identical():
    message = make_transitions()
    for checksum in (False, True):
        back = wire.decode(wire.encode(message, checksum=checksum), wire.Transitions, shape=SHAPE)
        assert (back.actor_id, back.seq, back.weights_version) == (3, 17, 42)
        assert back.priorities.dtype == np.float32
        assert back.priorities.tobytes() == message.priorities.tobytes()
        assert_same_batch(back.batch, message.batch)


def test_transitions_u8_codec_is_half_the_size_and_close():
    message = make_transitions()
    f16, u8 = wire.encode(message), wire.encode(message, uncertainty_codec="u8")
    assert len(u8) < 0.55 * len(f16)
    back = wire.decode(u8, wire.Transitions, shape=SHAPE)
    assert back.batch.uncertainty.dtype == np.float16
    error = np.abs(back.batch.uncertainty.astype(np.float32) - message.batch.uncertainty.astype(np.float32))
    assert error.max() <= 0.5 / 255 + 1e-3  # half a quantisation step, plus float16 rounding
    for name in ("cells", "agent", "action", "reward", "next_cells", "discount"):
        assert getattr(back.batch, name).tobytes() == getattr(message.batch, name).tobytes()


def test_u8_codec_of_an_all_zero_uncertainty():
    message = make_transitions(4)
    message.batch.uncertainty[:] = 0
    message.batch.next_uncertainty[:] = 0
    back = wire.decode(wire.encode(message, uncertainty_codec="u8"), wire.Transitions, shape=SHAPE)
    assert not back.batch.uncertainty.any() and not back.batch.next_uncertainty.any()


def test_empty_batch_round_trips():
    message = make_transitions(0)
    back = wire.decode(wire.encode(message, checksum=True), wire.Transitions, shape=SHAPE)
    assert len(back.batch) == 0 and back.priorities.shape == (0,)


def test_sample_request_and_reply_round_trip():
    request = wire.SampleRequest(request_id=5, batch_size=256, beta=0.4)
    assert wire.decode(wire.encode(request), wire.SampleRequest) == request
    reply = make_sample_reply()
    back = wire.decode(wire.encode(reply), wire.SampleReply, shape=SHAPE)
    scalars = (back.request_id, back.shard, back.total_priority, back.min_priority, back.size)
    assert scalars == (9, 1, 123.5, 0.01, 50_000)
    assert back.ids.dtype == np.int64 and back.ids.tobytes() == reply.ids.tobytes()
    assert back.probabilities.dtype == np.float64
    assert back.probabilities.tobytes() == reply.probabilities.tobytes()
    assert_same_batch(back.batch, reply.batch)


def test_priority_update_round_trip_and_cast():
    ids = np.arange(10, dtype=np.int32)  # the encoder casts to the field's dtype
    update = wire.PriorityUpdate(ids=ids, priorities=np.linspace(0, 2, 10))
    back = wire.decode(wire.encode(update), wire.PriorityUpdate)
    assert back.ids.dtype == np.int64 and np.array_equal(back.ids, ids)
    assert back.priorities.tobytes() == update.priorities.tobytes()


def test_weights_round_trip_keeps_dtypes_and_signature():
    weights = make_weights()
    back = wire.decode(wire.encode(weights, checksum=True), wire.Weights)
    assert (back.version, back.network, back.signature) == (12, "qnet-v1", weights.signature)
    assert back.arrays.keys() == weights.arrays.keys()
    for name, array in weights.arrays.items():
        assert back.arrays[name].dtype == array.dtype and back.arrays[name].shape == array.shape
        assert back.arrays[name].tobytes() == array.tobytes()
    as_f32 = {name: a.astype(np.float32) for name, a in weights.arrays.items()}
    assert wire.weights_signature("qnet-v1", as_f32) == weights.signature
    assert wire.weights_signature("qnet-v2", as_f32) != weights.signature


def test_a_status_with_a_bytes_value_name_is_refused():
    payload = msgpack.packb({"v": wire.FORMAT_VERSION, "kind": "status", "role": "actor", "id": 1,
                             "values": {"reward": 1.0, b"raw": 1}}, use_bin_type=True)
    with pytest.raises(wire.WireError, match=r"^status\.values: bad value name"):
        wire.decode(payload, wire.Status)


def test_weights_version_and_status_round_trip():
    announce = wire.WeightsVersion(version=12, network="qnet-v1", signature=make_weights().signature)
    assert wire.decode(wire.encode(announce), wire.WeightsVersion) == announce
    status = wire.Status(role="actor", id=2, values={"steps": 1200, "steps_per_s": 310.5, "bad_input.x": 0})
    back = wire.decode(wire.encode(status), wire.Status)
    assert back == status and type(back.values["steps"]) is int


def make_episode() -> wire.EpisodeReport:
    return wire.EpisodeReport(actor=3, lake=1, reward=-12.25, length=140, final_uncertainty=0.31,
                              final_water_uncertainty=0.42, collisions=2, distance=7.5, weights_version=60,
                              env_steps=5600)


def test_flow_signal_episode_report_and_stop_round_trip():
    for accepting in (0, 1):
        signal = wire.FlowSignal(shard=2, accepting=accepting, queue=17)
        assert wire.decode(wire.encode(signal), wire.FlowSignal) == signal
    episode = make_episode()
    back = wire.decode(wire.encode(episode), wire.EpisodeReport)
    assert back == episode and type(back.length) is int and type(back.reward) is float
    assert wire.decode(wire.encode(wire.Stop(by="launcher")), wire.Stop) == wire.Stop(by="launcher")


def test_an_episode_report_carries_an_episode_record_and_the_metrics_columns():
    """The actor sends ``EpisodeRecord``'s fields plus its id and env steps; the learner writes them as the
    floats the metrics row held when they travelled in a ``Status``."""
    import dataclasses

    from actors.actor import EpisodeRecord
    from learner.metrics import METRIC_COLUMNS

    record = EpisodeRecord(lake=1, reward=-12.25, length=140, final_uncertainty=0.31, final_water_uncertainty=0.42,
                           collisions=2, distance=7.5, weights_version=60)
    report = wire.EpisodeReport(actor=3, env_steps=5600, **dataclasses.asdict(record))
    assert report == make_episode()
    values = wire.decode(wire.encode(report), wire.EpisodeReport).as_floats()
    assert values == {**{k: float(v) for k, v in dataclasses.asdict(record).items()}, "actor": 3.0,
                      "env_steps": 5600.0}
    assert all(type(v) is float for v in values.values())
    learner_own = {"episode", "updates", "wall_seconds", "loss", "mean_q"}  # the learner adds these
    assert set(METRIC_COLUMNS) - learner_own <= set(values)


def test_each_meaning_has_its_own_kind():
    """A flow signal, an episode or a stop is not a status any more, nor one of the others: each decoder
    refuses the other kinds by name (the positive control: each takes its own)."""
    payloads = {wire.FlowSignal: wire.encode(wire.FlowSignal(0, 1, 0)), wire.EpisodeReport: wire.encode(make_episode()),
                wire.Stop: wire.encode(wire.Stop("launcher")),
                wire.Status: wire.encode(wire.Status("replay", 0, {"accepting": 1.0, "queue": 0.0}))}
    for expect in payloads:
        for kind, payload in payloads.items():
            if kind is expect:
                wire.decode(payload, expect)
                continue
            with pytest.raises(wire.WireError, match=rf"^kind: expected {expect.KIND}, got {kind.KIND}$"):
                wire.decode(payload, expect)


def test_a_message_of_an_older_format_version_is_refused_by_name():
    """A host of an older lakefleet in the run: every message it sends is refused naming its version and what
    to do, on the general decoder and on the layout reader's kinds alike; "v" stays the field, so the bad-input
    counter names it. The positive control: the same payload at this version is taken."""
    counter = BadInputCounter("learner-0")
    assert wire.FORMAT_VERSION == 4
    current = {wire.Status: wire.encode(wire.Status("actor", 1, {"steps": 5})),
               wire.FlowSignal: wire.encode(wire.FlowSignal(0, 1, 3)),
               wire.EpisodeReport: wire.encode(make_episode()),
               wire.Transitions: wire.encode(make_transitions(4))}
    for expect, payload in current.items():
        wire.decode(payload, expect, shape=SHAPE)
        for old in range(1, wire.FORMAT_VERSION):
            stale = tamper(payload, _set(("v",), old))
            with pytest.raises(wire.WireError) as refused:
                wire.decode(stale, expect, shape=SHAPE)
            assert refused.value.field == "v"
            assert str(refused.value) == (f"v: format version {old} is an older lakefleet's (this one speaks 4): "
                                          "upgrade every host of the run")
            counter.reject(refused.value)
    # the status a version-3 replay shard sent as its flow signal is refused for its version, not its kind
    v3_flow = msgpack.packb({"v": 3, "kind": "status", "role": "replay", "id": 0,
                             "values": {"accepting": 1.0, "queue": 0.0}}, use_bin_type=True)
    with pytest.raises(wire.WireError, match=r"^v: format version 3 is an older lakefleet's \(this one speaks 4\)"):
        wire.decode(v3_flow, wire.FlowSignal)
    for other in (0, -1, wire.FORMAT_VERSION + 1, "4", True):  # not an older lakefleet's: no such advice
        with pytest.raises(wire.WireError, match=r"^v: expected format version 4, got "):
            wire.decode(tamper(current[wire.Status], _set(("v",), other)), wire.Status)
    assert counter.total == 4 * (wire.FORMAT_VERSION - 1)


def test_decoded_arrays_are_read_only_views():
    back = wire.decode(wire.encode(make_transitions(4)), wire.Transitions, shape=SHAPE)
    assert not back.batch.uncertainty.flags.writeable


def test_encode_refuses_a_batch_with_wrong_dtypes():
    message = make_transitions(4)
    message.batch.cells = message.batch.cells.astype(np.int64)
    with pytest.raises(wire.WireError, match=r"transitions\.batch\.cells"):
        wire.encode(message)
    with pytest.raises(wire.WireError, match="uncertainty_codec"):
        wire.encode(make_transitions(4), uncertainty_codec="bf16")
    message = make_transitions(4)
    message.batch.next_uncertainty[1, 2] = np.nan  # u8 would hide it: refused at the sender
    with pytest.raises(wire.WireError, match=r"^transitions\.batch\.next_uncertainty: the u8 codec needs"):
        wire.encode(message, uncertainty_codec="u8")


def test_decode_needs_the_batch_shape():
    with pytest.raises(TypeError, match="shape"):
        wire.decode(wire.encode(make_transitions(2)), wire.Transitions)


# ----------------------------------------------------------------------------------------------- rejections


def _set(path: tuple[str, ...], value: Any) -> Callable[[dict], None]:
    def change(message: dict) -> None:
        target = message
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
    return change


def _delete(*path: str) -> Callable[[dict], None]:
    def change(message: dict) -> None:
        target = message
        for key in path[:-1]:
            target = target[key]
        del target[path[-1]]
    return change


def _array_bytes(array: np.ndarray) -> dict[str, Any]:
    return {"dtype": array.dtype.str, "shape": list(array.shape), "data": array.tobytes()}


def _poison(path: tuple[str, ...], index: int, value: float) -> Callable[[dict], None]:
    """Overwrite one element of the array at ``path`` (keeping its dtype)."""
    def change(message: dict) -> None:
        target = message
        for key in path:
            target = target[key]
        array = np.frombuffer(target["data"], dtype=target["dtype"]).copy()
        array.flat[index] = value
        target["data"] = array.tobytes()
    return change


def _u8(message: dict) -> None:
    message["batch"]["uncertainty_codec"] = "u8"
    message["batch"]["uncertainty_scale"] = 0.5  # > 1/255: 255 * scale would leave [0, 1]
    shape = message["batch"]["uncertainty_rows"]["shape"]
    message["batch"]["uncertainty_rows"] = _array_bytes(np.zeros(shape, dtype=np.uint8))


TRANSITION_CASES = {
    "wrong version": (_set(("v",), wire.FORMAT_VERSION + 1), r"^v: "),
    "previous version": (_set(("v",), wire.FORMAT_VERSION - 1), r"^v: format version \d+ is an older lakefleet's"),
    "version zero": (_set(("v",), 0), r"^v: expected format version"),
    "version as string": (_set(("v",), "1"), r"^v: "),
    "wrong kind": (_set(("kind",), "sample_request"), r"^kind: expected transitions"),
    "unknown kind": (_set(("kind",), "gossip"), r"^kind: unknown"),
    "missing field": (_delete("seq"), r"^transitions\.seq: missing"),
    "extra field": (_set(("colour",), 1), r"^transitions: unknown keys \['colour'\]"),
    "extra batch field": (_set(("batch", "nav"), 1), r"^transitions\.batch: unknown keys"),
    "missing batch field": (_delete("batch", "reward"), r"^transitions\.batch\.reward: missing"),
    "int as string": (_set(("seq",), "17"), r"^transitions\.seq: expected an integer"),
    "bool as int": (_set(("actor_id",), True), r"^transitions\.actor_id: expected an integer"),
    "negative int": (_set(("weights_version",), -1), r"^transitions\.weights_version: must lie in"),
    "wrong dtype": (_set(("priorities", "dtype"), "<f8"), r"^transitions\.priorities: dtype must be"),
    "big-endian dtype": (_set(("priorities", "dtype"), ">f4"), r"^transitions\.priorities: dtype must be"),
    "object dtype": (_set(("priorities", "dtype"), "|O"), r"^transitions\.priorities: dtype must be"),
    "batch wrong dtype": (_set(("batch", "cells", "dtype"), "<i4"), r"^transitions\.batch\.cells: dtype"),
    "wrong ndim": (_set(("priorities", "shape"), [8, 8]), r"^transitions\.priorities: expected 1 dim"),
    "shape not a list": (_set(("priorities", "shape"), 64), r"^transitions\.priorities: shape must be"),
    "negative dim": (_set(("priorities", "shape"), [-64]), r"^transitions\.priorities: shape must be"),
    "data shorter than shape": (_set(("priorities", "shape"), [65]), r"^transitions\.priorities: shape \[65"),
    "data as string": (_set(("priorities", "data"), "abcd"), r"^transitions\.priorities: data must be bytes"),
    "array not a map": (_set(("priorities",), [1.0, 2.0]), r"^transitions\.priorities: expected an array"),
    "array map extra key": (_set(("priorities", "order"), "F"), r"^transitions\.priorities: array map keys"),
    "huge declared shape": (_set(("priorities", "shape"), [2**62]), r"^transitions\.priorities: \d+ elem"),
    "huge 2-d declared shape": (_set(("batch", "uncertainty_rows", "shape"), [2**40, 2**40]),
                                r"^transitions\.batch\.uncertainty_rows: \d+ elements exceed"),
    "wrong n_water": (_set(("batch", "uncertainty_rows"), _array_bytes(np.zeros((64, 826), np.float16))),
                      r"^transitions\.batch\.uncertainty_rows: expected shape"),
    "row index past the rows": (_poison(("batch", "uncertainty_row"), 0, 128),
                                r"^transitions\.batch\.uncertainty_row: row indices must lie in \[0, 128\)"),
    "negative row index": (_poison(("batch", "next_uncertainty_row"), 3, -1),
                           r"^transitions\.batch\.next_uncertainty_row: row indices"),
    "row indices too few": (_set(("batch", "uncertainty_row"), _array_bytes(np.zeros(63, np.int32))),
                            r"^transitions\.batch\.uncertainty_row: expected shape \(64,\)"),
    "row index dtype": (_set(("batch", "uncertainty_row", "dtype"), "<i8"),
                        r"^transitions\.batch\.uncertainty_row: dtype must be"),
    "maps sent per transition": (_set(("batch", "uncertainty"), _array_bytes(np.zeros((64, 827), np.float16))),
                                 r"^transitions\.batch: unknown keys \['uncertainty'\]"),
    "lengths disagree": (_set(("priorities",), _array_bytes(np.ones(63, np.float32))),
                         r"^transitions: fields must have the same length"),
    "NaN priority": (_poison(("priorities",), 3, np.nan), r"^transitions\.priorities: contains NaN"),
    "negative priority": (_poison(("priorities",), 3, -1.0), r"^transitions\.priorities: values must be >="),
    "inf reward": (_poison(("batch", "reward"), 0, np.inf), r"^transitions\.batch\.reward: contains NaN"),
    "NaN uncertainty": (_poison(("batch", "uncertainty_rows"), 5, np.nan),
                        r"^transitions\.batch\.uncertainty_rows: values must be finite"),
    "uncertainty above 1": (_poison(("batch", "uncertainty_rows"), 64 * N_WATER + 5, 2.0),
                            r"^transitions\.batch\.uncertainty_rows: values must be finite"),
    "cell off the grid": (_poison(("batch", "cells"), 0, 58), r"^transitions\.batch\.cells: cells must lie"),
    "boat index too big": (_poison(("batch", "agent"), 0, 4), r"^transitions\.batch\.agent"),
    "heading too big": (_poison(("batch", "action"), 0, 8), r"^transitions\.batch\.action"),
    "bad codec": (_set(("batch", "uncertainty_codec"), "png"), r"^transitions\.batch\.uncertainty_codec"),
    "u8 scale too big": (_u8, r"^transitions\.batch\.uncertainty_scale: must lie in"),
    "crc as string": (_set(("crc32",), "0"), r"^transitions\.crc32: expected an integer"),
}


@pytest.mark.parametrize("case", sorted(TRANSITION_CASES))
def test_transitions_decode_rejects(case: str):
    change, field = TRANSITION_CASES[case]
    bad = tamper(wire.encode(make_transitions()), change)
    with pytest.raises(wire.WireError, match=field):
        wire.decode(bad, wire.Transitions, shape=SHAPE)


def test_checksum_catches_a_flipped_bit():
    message = make_transitions(8)
    payload = bytearray(wire.encode(message, checksum=True))
    offset = payload.find(message.batch.reward.tobytes())
    assert offset > 0
    payload[offset] ^= 0x01  # lowest mantissa bit of reward[0]: still a valid, finite float
    with pytest.raises(wire.WireError, match=r"^transitions\.crc32: checksum mismatch"):
        wire.decode(bytes(payload), wire.Transitions, shape=SHAPE)


@pytest.mark.parametrize("seed", range(20))
def test_random_bytes_are_rejected(seed: int):
    payload = np.random.default_rng(seed).integers(0, 256, 1 + seed * 37, dtype=np.uint8).tobytes()
    with pytest.raises(wire.WireError, match=r"^(message|v|kind): "):
        wire.decode(payload, wire.Transitions, shape=SHAPE)


def test_truncated_messages_are_rejected():
    payload = wire.encode(make_transitions(8))
    for cut in (0, 1, 5, 40, len(payload) // 2, len(payload) - 1):
        with pytest.raises(wire.WireError, match=r"^message: "):
            wire.decode(payload[:cut], wire.Transitions, shape=SHAPE)
    with pytest.raises(wire.WireError, match=r"^message: not valid msgpack \(ExtraData"):
        wire.decode(payload + b"\x00", wire.Transitions, shape=SHAPE)


@pytest.mark.parametrize("payload, problem", [
    (b"\xdd\xff\xff\xff\xff", "exceeds max_array_len"),  # a list declaring 4G items
    (b"\xdf\xff\xff\xff\xff", "exceeds max_map_len"),  # a map declaring 4G entries
    (b"\xc6\xff\xff\xff\xf0" + b"x" * 16, "incomplete input"),  # bin declaring 4 GB, 16 bytes present
    (b"\xdb\x00\x01\x00\x00" + b"x" * 2**16, "exceeds max_str_len"),  # a 64 KB string
    (msgpack.packb(msgpack.ExtType(1, b"obj")), "exceeds max_ext_len"),  # no ext types at all
    (msgpack.packb({1: 2}), "int is not allowed for map key"),
    (b"\x91" * 5000, "StackError"),  # nesting too deep
    (msgpack.packb([1, 2]), "expected a map"),
])
def test_msgpack_level_garbage_is_rejected_before_allocating(payload: bytes, problem: str):
    with pytest.raises(wire.WireError, match=r"^message: ") as caught:
        wire.decode(payload, wire.Status)
    assert problem in str(caught.value)


def test_oversized_message_is_rejected(monkeypatch):
    payload = wire.encode(make_transitions(8))
    monkeypatch.setattr(codecs, "MAX_MESSAGE_BYTES", len(payload) - 1)
    with pytest.raises(wire.WireError, match=r"^message: \d+ bytes exceed MAX_MESSAGE_BYTES"):
        wire.decode(payload, wire.Transitions, shape=SHAPE)
    with pytest.raises(wire.WireError, match=r"^transitions: \d+ bytes exceed"):
        wire.encode(make_transitions(8))
    with pytest.raises(wire.WireError, match=r"^message: expected bytes"):
        wire.decode("not bytes", wire.Transitions, shape=SHAPE)  # type: ignore[arg-type]


def test_too_many_elements_is_rejected(monkeypatch):
    payload = wire.encode(make_transitions(8))
    monkeypatch.setattr(codecs, "MAX_ARRAY_ELEMENTS", 16 * N_WATER - 1)  # 8 random maps and 8 next ones
    with pytest.raises(wire.WireError, match=r"^transitions\.batch\.uncertainty_rows: 13232 elements exceed"):
        wire.decode(payload, wire.Transitions, shape=SHAPE)


def test_an_actors_message_sends_each_map_once_and_a_sample_each_one():
    """Three lakes, four boats, two steps, as an actor folds them: a step's boats share their lake's map and
    a step's next map is the following step's, so 3 lakes x 3 steps = 9 distinct maps for 24 transitions
    (48 maps). The oracle of what arrives is the batch that was sent; the count of rows is written out."""
    rng = np.random.default_rng(5)
    lakes, boats, steps = 3, N_AGENTS, 2
    maps = rng.random((lakes, steps + 1, N_WATER)).astype(np.float16)
    message = make_transitions(lakes * boats * steps)
    order = [(t, lake, boat) for t in range(steps) for lake in range(lakes) for boat in range(boats)]
    message.batch.uncertainty[:] = [maps[lake, t] for t, lake, _ in order]
    message.batch.next_uncertainty[:] = [maps[lake, t + 1] for t, lake, _ in order]
    for codec in ("f16", "u8"):
        payload = wire.encode(message, uncertainty_codec=codec)
        raw = msgpack.unpackb(payload)["batch"]
        assert raw["uncertainty_rows"]["shape"] == [lakes * (steps + 1), N_WATER], codec
        back = wire.decode(payload, wire.Transitions, shape=SHAPE).batch
        tolerance = 0 if codec == "f16" else 1 / 510 + 1e-3
        for name in ("uncertainty", "next_uncertainty"):
            np.testing.assert_allclose(getattr(back, name).astype(np.float32),
                                       getattr(message.batch, name).astype(np.float32), atol=tolerance)
        assert not back.uncertainty.flags.writeable
    assert len(payload) < 0.25 * len(wire.encode(make_transitions(lakes * boats * steps), uncertainty_codec="u8"))
    reply = make_sample_reply(8)
    reply.batch.uncertainty[:] = reply.batch.uncertainty[0]  # equal maps, but a sample does not look for them
    raw = msgpack.unpackb(wire.encode(reply))["batch"]
    assert raw["uncertainty_rows"]["shape"] == [16, N_WATER]
    assert np.array_equal(wire.decode(wire.encode(reply), wire.SampleReply, shape=SHAPE).batch.uncertainty,
                          reply.batch.uncertainty)


def test_a_few_rows_do_not_unfold_past_the_element_limit(monkeypatch):
    """Eight transitions sharing one map: every array of the message is small, but the batch it unfolds into
    is not; the limit holds for what decode would build. Positive control: one element more is allowed."""
    message = make_transitions(8)
    message.batch.uncertainty[:] = message.batch.uncertainty[0]
    message.batch.next_uncertainty[:] = message.batch.uncertainty[0]
    payload = wire.encode(message)
    monkeypatch.setattr(codecs, "MAX_ARRAY_ELEMENTS", 8 * N_WATER - 1)
    with pytest.raises(wire.WireError, match=r"^transitions\.batch: 8 transitions of 827 cells exceed"):
        wire.decode(payload, wire.Transitions, shape=SHAPE)
    monkeypatch.setattr(codecs, "MAX_ARRAY_ELEMENTS", 8 * N_WATER)
    assert np.array_equal(wire.decode(payload, wire.Transitions, shape=SHAPE).batch.uncertainty,
                          message.batch.uncertainty)


def test_sample_messages_reject_bad_values():
    request = wire.encode(wire.SampleRequest(request_id=1, batch_size=64, beta=0.4))
    for change, field in [(_set(("beta",), float("nan")), r"sample_request\.beta: must be finite"),
                          (_set(("beta",), 1.5), r"sample_request\.beta: must lie in"),
                          (_set(("batch_size",), 0), r"sample_request\.batch_size: must lie in"),
                          (_set(("batch_size",), 10**9), r"sample_request\.batch_size: must lie in")]:
        with pytest.raises(wire.WireError, match=field):
            wire.decode(tamper(request, change), wire.SampleRequest)
    reply = wire.encode(make_sample_reply(8))
    for change, field in [(_poison(("probabilities",), 0, 1.5), r"^sample_reply\.probabilities: values must"),
                          (_poison(("ids",), 0, -3), r"^sample_reply\.ids: values must be >= 0"),
                          (_set(("total_priority",), float("inf")), r"^sample_reply\.total_priority: must"),
                          (_set(("ids",), _array_bytes(np.arange(7))), r"^sample_reply: fields must have")]:
        with pytest.raises(wire.WireError, match=field):
            wire.decode(tamper(reply, change), wire.SampleReply, shape=SHAPE)


def test_priority_update_rejects_nan_and_mismatch():
    update = wire.encode(wire.PriorityUpdate(ids=np.arange(4), priorities=np.ones(4)))
    with pytest.raises(wire.WireError, match=r"^priority_update\.priorities: contains NaN"):
        wire.decode(tamper(update, _poison(("priorities",), 1, np.nan)), wire.PriorityUpdate)
    with pytest.raises(wire.WireError, match=r"^priority_update: fields must have the same length"):
        wire.decode(tamper(update, _set(("ids",), _array_bytes(np.arange(5)))), wire.PriorityUpdate)


def test_weights_reject_bad_arrays_and_signature():
    payload = wire.encode(make_weights())
    cases = [
        (_poison(("arrays", "conv1.bias"), 0, np.inf), r"^weights\.arrays\.conv1\.bias: contains NaN"),
        (_set(("arrays", "conv1.bias", "dtype"), "<f8"), r"^weights\.arrays\.conv1\.bias: dtype must be"),
        (_set(("arrays", "conv1.bias", "shape"), [1] * 9), r"^weights\.arrays\.conv1\.bias: expected <= 8"),
        (_set(("arrays", "../etc"), _array_bytes(np.ones(2, np.float32))), r"^weights\.arrays: bad array"),
        # msgpack lets bytes keys through its strict_map_key; they must be refused, not raise a TypeError
        (_set(("arrays", b"conv9"), _array_bytes(np.ones(2, np.float32))), r"^weights\.arrays: bad array"),
        (_set(("arrays",), {}), r"^weights\.arrays: expected a non-empty map"),
        (_set(("arrays", "conv1.bias", "shape"), [4, 4]), r"^weights\.signature: does not match"),
        (_set(("signature",), "0" * 16), r"^weights\.signature: does not match"),
        (_set(("signature",), "xyz"), r"^weights\.signature: must match"),
        (_set(("network",), "a/b"), r"^weights\.network: must match"),
    ]
    for change, field in cases:
        with pytest.raises(wire.WireError, match=field):
            wire.decode(tamper(payload, change), wire.Weights)


def test_weights_total_elements_are_limited(monkeypatch):
    payload = wire.encode(make_weights())
    monkeypatch.setattr(codecs, "MAX_ARRAY_ELEMENTS", 600)  # each tensor fits, all of them do not
    with pytest.raises(wire.WireError, match=r"^weights\.arrays: more than 600 elements in all"):
        wire.decode(payload, wire.Weights)


def test_status_rejects_bad_values():
    payload = wire.encode(wire.Status(role="replay", id=0, values={"inserts_per_s": 10.0}))
    for change, field in [(_set(("values", "x"), float("nan")), r"^status\.values\.x: expected a finite"),
                          (_set(("values", "x"), True), r"^status\.values\.x: expected a finite"),
                          (_set(("values", "x"), "fast"), r"^status\.values\.x: expected a finite"),
                          (_set(("values", "a b"), 1), r"^status\.values: bad value name"),
                          (_set(("values",), [1, 2]), r"^status\.values: expected a map"),
                          (_set(("role",), "Actor/1"), r"^status\.role: must match")]:
        with pytest.raises(wire.WireError, match=field):
            wire.decode(tamper(payload, change), wire.Status)


def test_flow_signal_rejects_bad_values():
    payload = wire.encode(wire.FlowSignal(shard=1, accepting=1, queue=4))
    for change in (_set(("accepting",), 0), _set(("queue",), 0), _set(("shard",), 7)):  # the positive controls
        wire.decode(tamper(payload, change), wire.FlowSignal)
    for change, field in [(_set(("accepting",), 2), r"^flow_signal\.accepting: must lie in \[0, 1\]"),
                          (_set(("accepting",), True), r"^flow_signal\.accepting: expected an integer"),
                          (_set(("accepting",), 1.0), r"^flow_signal\.accepting: expected an integer"),
                          (_set(("queue",), -1), r"^flow_signal\.queue: must lie in"),
                          (_set(("shard",), "0"), r"^flow_signal\.shard: expected an integer"),
                          (_delete("queue"), r"^flow_signal\.queue: missing"),
                          (_set(("values",), {}), r"^flow_signal: unknown keys \['values'\]")]:
        with pytest.raises(wire.WireError, match=field):
            wire.decode(tamper(payload, change), wire.FlowSignal)


def test_episode_report_rejects_bad_values():
    payload = wire.encode(make_episode())
    for change in (_set(("reward",), 3), _set(("distance",), 0.0), _set(("final_uncertainty",), 1.0)):
        wire.decode(tamper(payload, change), wire.EpisodeReport)  # the positive controls: an int is a number
    for change, field in [(_set(("reward",), float("nan")), r"^episode_report\.reward: must be finite"),
                          (_set(("final_uncertainty",), float("inf")), r"^episode_report\.final_uncertainty: must"),
                          (_set(("length",), 140.0), r"^episode_report\.length: expected an integer"),
                          (_set(("collisions",), -1), r"^episode_report\.collisions: must lie in"),
                          (_set(("distance",), -0.5), r"^episode_report\.distance: must lie in"),
                          (_set(("actor",), True), r"^episode_report\.actor: expected an integer"),
                          (_delete("env_steps"), r"^episode_report\.env_steps: missing"),
                          (_set(("values",), {"reward": 1.0}), r"^episode_report: unknown keys \['values'\]")]:
        with pytest.raises(wire.WireError, match=field):
            wire.decode(tamper(payload, change), wire.EpisodeReport)


def test_stop_rejects_a_bad_role():
    payload = wire.encode(wire.Stop(by="launcher"))
    wire.decode(tamper(payload, _set(("by",), "learner_host")), wire.Stop)  # the positive control
    for change, field in [(_set(("by",), "Launcher/0"), r"^stop\.by: must match"),
                          (_set(("by",), ""), r"^stop\.by: must match"),
                          (_set(("by",), 1), r"^stop\.by: expected a string"),
                          (_delete("by"), r"^stop\.by: missing"),
                          (_set(("stopping",), 1.0), r"^stop: unknown keys \['stopping'\]")]:
        with pytest.raises(wire.WireError, match=field):
            wire.decode(tamper(payload, change), wire.Stop)


# ------------------------------------------------------------------------------------------- bad input log


def test_bad_input_counter_counts_every_reject_and_logs_once_per_period(caplog):
    now = [100.0]
    counter = BadInputCounter("shard 0 insert", period_s=10.0, max_reasons=2, clock=lambda: now[0])
    errors = [wire.WireError("transitions.batch.cells", "cells must lie on the 58x38 grid"),
              wire.WireError("transitions.seq", "missing")]
    with caplog.at_level(logging.WARNING, logger="common.protocol.wire"):
        logged = [counter.reject(errors[0]) for _ in range(5)] + [counter.reject(errors[1])]
        assert logged == [True, False, False, False, False, True]
        now[0] += 10.5
        assert counter.reject(errors[0]) is True
        assert counter.reject(ValueError("third reason")) is True  # counted as "other"
    assert counter.counts == {"transitions.batch.cells": 6, "transitions.seq": 1, "other": 1}
    assert counter.total == 8
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 4
    assert "transitions.batch.cells: cells must lie" in lines[0] and lines[0].startswith("shard 0 insert")
    assert "dropped 5 bad input(s) since the last line" in lines[2]  # the 4 suppressed plus this one


# ------------------------------------------------------------------------------------------- repeated use
# (the codec's speed is `lakefleet bench pipeline`'s "wire and weights" table, not a test's)


def test_encoding_a_message_again_gives_the_same_bytes_and_leaves_it_unchanged():
    """An actor encodes each message once, a benchmark many times: encoding is a function of the message
    (the same bytes every time, the message's arrays untouched, for both codecs with the crc32), and each
    decode of one payload is the message that was sent (f16: byte for byte; u8: within half a step)."""
    message = make_transitions(64)
    before = {name: getattr(message.batch, name).tobytes() for name in TransitionBatch.field_names()}
    priorities = message.priorities.tobytes()
    for codec in ("f16", "u8"):
        payloads = {wire.encode(message, uncertainty_codec=codec, checksum=True) for _ in range(5)}
        assert len(payloads) == 1, codec
        assert {name: getattr(message.batch, name).tobytes() for name in before} == before, codec
        assert message.priorities.tobytes() == priorities
        payload = payloads.pop()
        for _ in range(3):
            back = wire.decode(payload, wire.Transitions, shape=SHAPE)  # checks the crc32
            assert (back.actor_id, back.seq, back.weights_version) == (3, 17, 42)
            assert back.priorities.tobytes() == priorities
            if codec == "f16":
                assert_same_batch(back.batch, message.batch)
                continue
            for name in ("uncertainty", "next_uncertainty"):
                sent = getattr(message.batch, name).astype(np.float32)
                assert np.abs(getattr(back.batch, name).astype(np.float32) - sent).max() <= 0.5 / 255 + 1e-3
            for name in set(before) - {"uncertainty", "next_uncertainty"}:
                assert getattr(back.batch, name).tobytes() == before[name], name
    # positive control: a changed message encodes to other bytes
    message.batch.reward[0] += 1.0
    assert wire.encode(message, checksum=True) != wire.encode(make_transitions(64), checksum=True)


def test_batch_check_kernels_match_their_numpy_twins():
    """``unit_f16`` and ``cells_on_grid`` (one-pass numba) against the numpy checks, on random bit patterns
    that cover every float16 class (negative, -0.0, NaN, inf, above 1) and on cells just off the grid."""
    from common.protocol.transition import cells_on_grid, cells_on_grid_reference, unit_f16, unit_f16_reference

    rng = np.random.default_rng(11)
    special = np.array([0x0000, 0x8000, 0x3C00, 0x3C01, 0x7C00, 0x7E00, 0xFC00, 0x8001, 0xBC00], np.uint16)
    every = np.arange(2**16, dtype=np.uint16)
    for bad in every[::97]:
        assert unit_f16(np.array([bad]).view(np.float16)) == unit_f16_reference(np.array([bad]).view(np.float16))
    for _ in range(300):
        values = rng.random((int(rng.integers(0, 5)), 17)).astype(np.float16)
        if values.size and rng.random() < 0.6:
            values.reshape(-1).view(np.uint16)[rng.integers(values.size)] = rng.choice(special)
        assert unit_f16(values) == unit_f16_reference(values)
        shape = (int(rng.integers(1, 60)), int(rng.integers(1, 40)))
        cells = np.stack([rng.integers(0, shape[0], (3, 4)), rng.integers(0, shape[1], (3, 4))], -1)
        cells = cells.astype(np.int16)
        if rng.random() < 0.6:
            cells[rng.integers(3), rng.integers(4), rng.integers(2)] = rng.choice([-1, shape[0], shape[1], -32768])
        assert cells_on_grid(cells, shape) == cells_on_grid_reference(cells, shape)



@pytest.mark.parametrize("seed", range(6))
def test_distinct_rows_keeps_each_bit_pattern_once_in_first_seen_order(seed: int) -> None:
    from common.protocol.transition import distinct_rows

    rng = np.random.default_rng(seed)
    pool = rng.random((int(rng.integers(2, 9)), 11)).astype(np.float16)
    pool[0, 0] = np.float16(-0.0)  # bits, not values: -0.0 and 0.0 are different rows
    pool[1] = pool[0]
    pool[1, 0] = np.float16(0.0)
    maps = pool[rng.integers(0, len(pool), int(rng.integers(1, 40)))]
    rows, index = distinct_rows(maps)
    assert index.dtype == np.int32 and rows[index].tobytes() == maps.tobytes()  # it gives the maps back
    assert len({row.tobytes() for row in rows}) == len(rows) == len({row.tobytes() for row in maps})
    firsts = [int(index[k]) for k in range(len(index)) if index[k] not in index[:k]]
    assert firsts == list(range(len(rows)))  # rows numbered as the maps first show them
    unshared, identity = distinct_rows(maps, share=False)
    assert unshared is maps and np.array_equal(identity, np.arange(len(maps)))


def _faulty(batch: TransitionBatch, rng: np.random.Generator) -> TransitionBatch:
    """``batch`` with, now and then, one value just outside what ``validate`` allows."""
    faults = {
        "reward": [np.nan, np.inf, -np.inf],
        "discount": [np.nan, -0.01, 1.01, np.inf],
        "action": [8, 255],
        "agent": [-1, N_AGENTS, 32767],
        "demo": [2, 255],
        "cells": [-1, GRID[0], GRID[1], -32768],
        "next_cells": [-1, GRID[0], GRID[1]],
    }
    if rng.random() < 0.25:
        return batch
    name = list(faults)[int(rng.integers(len(faults)))]
    value = getattr(batch, name).copy()
    flat = value.reshape(-1)
    flat[rng.integers(flat.size)] = rng.choice(faults[name])
    setattr(batch, name, value)
    return batch


def test_the_value_kernels_match_their_numpy_twins():
    """``validate``'s one-pass value kernel says "bad" exactly when its numpy twin names a field, on random
    batches with one value just off its range (or none); and ``finite_within`` against numpy."""
    from common.protocol.transition import finite_within, finite_within_reference

    rng = np.random.default_rng(3)
    verdicts = set()
    for k in range(300):
        batch = _faulty(make_batch(int(rng.integers(1, 9)), seed=k), rng)
        shape = GRID if rng.random() < 0.8 else None
        try:
            batch.validate_values_reference(N_AGENTS, shape)
            expected = None
        except ValueError as err:
            expected = str(err).split(":")[0]
        try:
            batch.validate(N_WATER, N_AGENTS, shape)
            got = None
        except ValueError as err:
            got = str(err).split(":")[0]
        assert got == expected
        verdicts.add(got)
    assert None in verdicts and len(verdicts) >= 6  # both verdicts, and most fields, were met
    for _ in range(300):
        values = rng.normal(size=int(rng.integers(0, 6))).astype(rng.choice([np.float32, np.float64]))
        if values.size and rng.random() < 0.5:
            values[rng.integers(values.size)] = rng.choice([np.nan, np.inf, -np.inf, -0.0, 5.0])
        lo, hi = rng.choice([None, 0.0, -1.0]), rng.choice([None, 1.0, 4.0])
        assert finite_within(values, lo, hi) == finite_within_reference(values, lo, hi)


def test_row_run_matches_numpy():
    from common.protocol.transition import row_run

    rng = np.random.default_rng(4)
    for _ in range(400):
        n_rows = int(rng.integers(1, 12))
        start = int(rng.integers(0, n_rows))
        index = (start + np.arange(int(rng.integers(1, n_rows - start + 1)))).astype(np.int32)
        if rng.random() < 0.6:
            index[rng.integers(len(index))] = rng.integers(-2, n_rows + 2)
        if np.any(index < 0) or np.any(index >= n_rows):
            expected = -1
        elif np.all(np.diff(index) == 1):
            expected = int(index[0])
        else:
            expected = -2
        assert row_run(index, n_rows) == expected


def test_a_decoded_batch_gathers_its_maps_only_when_read():
    """The decoder hands a shard the rows as they came: validating and storing them gathers no map, and a
    map read later is the one that was sent (read-only, like every decoded array)."""
    from bench.pipeline import _an_actors_message

    batch, _config = _an_actors_message()  # shared maps: not a run of rows, so gathered on first read
    message = wire.decode(wire.encode(wire.Transitions(0, 0, 0, np.ones(len(batch), np.float32), batch)),
                          wire.Transitions, shape=SHAPE)
    got = message.batch
    got.validate(N_WATER, N_AGENTS, GRID, maps_checked=True)
    assert "uncertainty" not in vars(got) and "next_uncertainty" not in vars(got)  # nothing gathered yet
    assert len(got.map_rows.rows) < len(batch)  # the rows are shared: the positive control of the laziness
    assert_same_batch(got, batch)
    assert not got.uncertainty.flags.writeable
    with pytest.raises(AttributeError):
        got.no_such_field  # noqa: B018 - the attribute lookup is the test


def test_a_batch_of_rows_checks_its_indices():
    """``validate`` on a ``from_rows`` batch refuses an index past the rows (what gathering it would read)
    without gathering; the same batch with its indices in range passes (the positive control)."""
    from common.protocol.transition import MapRows

    batch = make_batch(4)
    maps = ("uncertainty", "next_uncertainty")
    fields = {f: getattr(batch, f) for f in TransitionBatch.field_names() if f not in maps}
    rows = np.concatenate([batch.uncertainty, batch.next_uncertainty])
    good = MapRows(rows, np.arange(4, dtype=np.int32), np.arange(4, 8, dtype=np.int32))
    TransitionBatch.from_rows(good, **fields).validate(N_WATER, N_AGENTS, GRID)
    bad = MapRows(rows, np.arange(4, dtype=np.int32), np.array([4, 5, 6, 8], np.int32))
    lazy = TransitionBatch.from_rows(bad, **fields)
    with pytest.raises(ValueError, match="next_uncertainty: row indices"):
        lazy.validate(N_WATER, N_AGENTS, GRID)
    assert "next_uncertainty" not in vars(lazy)


# ----------------------------------------------------------------------------------------------------------
# The layout reader (``common.protocol.layout``) against the general decoder


def _outcome(payload: bytes, expect: type, layout: bool) -> tuple[str, Any]:
    """What ``decode`` makes of ``payload``: ("error", field) or ("ok", every field's bytes)."""
    try:
        message = wire.decode(payload, expect, shape=SHAPE, layout=layout)
    except wire.WireError as err:
        return "error", err.field
    got: dict[str, Any] = {}
    for name in message.__dataclass_fields__:
        value = getattr(message, name)
        if isinstance(value, TransitionBatch):
            for f in TransitionBatch.field_names():
                array = getattr(value, f)
                got[f"{name}.{f}"] = (array.dtype.str, array.shape, array.tobytes(), array.flags.writeable)
        elif isinstance(value, np.ndarray):
            got[name] = (value.dtype.str, value.shape, value.tobytes(), value.flags.writeable)
        else:
            got[name] = (type(value).__name__, value)
    return "ok", got


def test_the_layout_reader_reads_every_integer_and_length_format_msgpack_writes():
    """A hand-made program against msgpack's own encoder (the oracle): every unsigned integer width, each
    string and bin header width; a signed-format or too-large integer, a longer map and a trailing byte
    are not the layout (the general decoder then reads them)."""
    from common.protocol import layout

    program = layout.Program()
    program.map(3)
    program.str("n")
    number = program.uint()
    program.str("k" * 40)  # str8: longer than a fixstr
    program.str("x")
    program.str("a")
    array = program.array("<i2", 2, 2)
    compiled = program.compile()

    def read(value: dict) -> tuple[bool, np.ndarray]:
        out = np.full(program.slots, -1, dtype=np.int64)
        payload = msgpack.packb(value, use_bin_type=True)
        return layout.read(np.frombuffer(payload, np.uint8), compiled, out, 2**20), out

    data = np.arange(6, dtype="<i2").reshape(2, 3)
    for n in (0, 5, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**63 - 1):
        for rows in (2, 300, 70_000):  # bin8, bin16, bin32
            block = np.zeros((rows, 3), "<i2")
            ok, out = read({"n": n, "k" * 40: "x", "a": {"dtype": "<i2", "shape": [rows, 3], "data": block.tobytes()}})
            assert ok and out[number] == n and list(out[array + 1:array + 3]) == [rows, 3], (n, rows)
    good = {"n": 7, "k" * 40: "x", "a": {"dtype": "<i2", "shape": [2, 3], "data": data.tobytes()}}
    ok, out = read(good)
    assert ok
    payload = msgpack.packb(good, use_bin_type=True)
    assert payload[out[array]:out[array] + data.nbytes] == data.tobytes()  # the offset is the data's
    assert read({**good, "n": 2**63})[0] is False  # above int64
    assert read({**good, "extra": 1})[0] is False
    assert read({**good, "a": {**good["a"], "dtype": "<i4"}})[0] is False
    assert read({**good, "a": {**good["a"], "shape": [3, 2, 1]}})[0] is False
    assert read({**good, "a": {**good["a"], "data": data.tobytes()[:-1]}})[0] is False
    assert read({**good, "a": {**good["a"], "data": data.tobytes().decode("latin-1")}})[0] is False  # a str
    signed = msgpack.packb(good, use_bin_type=True).replace(b"\xa1n\x07", b"\xa1n\xd0\x07")  # int8 7
    out = np.zeros(program.slots, np.int64)
    assert layout.read(np.frombuffer(signed, np.uint8), compiled, out, 2**20) is False
    assert msgpack.unpackb(signed)["n"] == 7  # the same value to msgpack: only the format differs
    assert layout.read(np.frombuffer(payload + b"\x00", np.uint8), compiled, out, 2**20) is False
    assert layout.read(np.frombuffer(payload[:-1], np.uint8), compiled, out, 2**20) is False


@pytest.mark.parametrize("n", [0, 1, 7, 64])
def test_the_layout_reader_decodes_what_the_general_decoder_decodes(n: int) -> None:
    """Every message ``encode`` writes of the two laid-out kinds is read by the layout reader and comes out
    as the general decoder gives it; a checksum or the u8 codec goes the general way."""
    from bench.pipeline import _an_actors_message

    actors, _config = _an_actors_message()
    for batch in (make_batch(n, n), actors.take(np.arange(min(n, len(actors))))):
        message = wire.Transitions(3, 2**40, n, np.random.default_rng(n).random(len(batch)).astype(np.float32),
                                   batch)
        payload = wire.encode(message)
        assert wire.read_by_layout(payload, wire.Transitions)
        assert _outcome(payload, wire.Transitions, True) == _outcome(payload, wire.Transitions, False)
        assert _outcome(payload, wire.Transitions, True)[0] == "ok"
        for other in (wire.encode(message, checksum=True), wire.encode(message, uncertainty_codec="u8")):
            assert not wire.read_by_layout(other, wire.Transitions)
            assert wire.decode(other, wire.Transitions, shape=SHAPE).seq == 2**40
    update = wire.encode(wire.PriorityUpdate(np.arange(n, dtype=np.int64), np.linspace(0, 1, n)))
    assert wire.read_by_layout(update, wire.PriorityUpdate)
    assert _outcome(update, wire.PriorityUpdate, True) == _outcome(update, wire.PriorityUpdate, False)
    assert not wire.read_by_layout(wire.encode(make_sample_reply(4)), wire.SampleReply)  # floats: not laid out
    for signal in (wire.FlowSignal(0, 0, 0), wire.FlowSignal(3, 1, 2**40)):  # every actor hears these each 20 ms
        payload = wire.encode(signal)
        assert wire.read_by_layout(payload, wire.FlowSignal)
        assert _outcome(payload, wire.FlowSignal, True) == _outcome(payload, wire.FlowSignal, False)
        assert wire.decode(payload, wire.FlowSignal) == signal
    assert not wire.read_by_layout(wire.encode(make_episode()), wire.EpisodeReport)  # floats: not laid out


def byte_mutations(payload: bytes, rng: np.random.Generator, n: int) -> list[bytes]:
    """``n`` copies of ``payload``, each with one byte changed: a flipped bit or an overwritten byte."""
    out = []
    for _ in range(n):
        bad = bytearray(payload)
        where = int(rng.integers(0, len(bad)))
        if rng.random() < 0.5:
            bad[where] ^= 1 << int(rng.integers(0, 8))
        else:
            bad[where] = int(rng.integers(0, 256))
        out.append(bytes(bad))
    return out


@pytest.mark.parametrize("seed", range(6))
def test_the_layout_reader_agrees_with_the_general_decoder_on_broken_messages(seed: int) -> None:
    """Bit flips, overwritten bytes, cuts and the tampered cases above: ``decode`` gives the same message or
    refuses naming the same field whether or not the layout reader reads the payload. Both kinds of broken
    message occur (the positive controls): ones the layout reader takes and the value checks refuse, and ones
    it leaves to the general decoder."""
    rng = np.random.default_rng(seed)
    payload = wire.encode(make_transitions(int(rng.integers(1, 40)), seed))
    broken = [tamper(wire.encode(make_transitions()), change) for change, _ in TRANSITION_CASES.values()]
    broken += byte_mutations(payload, rng, 150)
    broken += [payload[:int(cut)] for cut in rng.integers(0, len(payload), 20)]
    taken = refused_taken = 0
    for bad in broken:
        fast, slow = _outcome(bad, wire.Transitions, True), _outcome(bad, wire.Transitions, False)
        assert fast == slow, (fast[1] if fast[0] == "error" else "ok", slow[1] if slow[0] == "error" else "ok")
        if wire.read_by_layout(bad, wire.Transitions):
            taken += 1
            refused_taken += fast[0] == "error"
    assert refused_taken > 0 and taken < len(broken)


def test_the_layout_reader_agrees_with_the_general_decoder_on_broken_flow_signals() -> None:
    """The flow signal is laid out too (integers only): flipped bits, overwritten bytes and an older version
    give the same message or the same refused field either way, and both kinds of broken signal occur."""
    rng = np.random.default_rng(11)
    payload = wire.encode(wire.FlowSignal(shard=1, accepting=1, queue=5))
    broken = [tamper(payload, _set(("v",), 3)), tamper(payload, _set(("accepting",), 2))]
    broken += byte_mutations(payload, rng, 300)
    taken = refused_taken = 0
    for bad in broken:
        fast, slow = _outcome(bad, wire.FlowSignal, True), _outcome(bad, wire.FlowSignal, False)
        assert fast == slow, (bad, fast, slow)
        if wire.read_by_layout(bad, wire.FlowSignal):
            taken += 1
            refused_taken += fast[0] == "error"
    assert refused_taken > 0 and taken < len(broken)
    assert not wire.read_by_layout(broken[0], wire.FlowSignal)  # an older version: the general decoder names it
