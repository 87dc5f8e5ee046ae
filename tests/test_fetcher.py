"""The actor's ``WeightsFetcher`` against the learner's ``WeightsServer``, over real Zenoh sessions on 127.0.0.1.

The learner's side is its own publishing code (``learner.service.WeightsServer``, the encoded ``wire.Weights``
answering ``weights/latest`` and a ``WeightsVersion`` announcement); the expected weights are the learner's
own arrays (``DQNLearner.weights``), compared tensor by tensor, byte for byte. A newer version must replace an
older one, also one the actor has not taken yet; bad announcements and bad answers are refused and counted
while the fetcher goes on, and a good version after them is taken (the positive control).
"""

from __future__ import annotations

import dataclasses
import threading
import time
import types
from collections.abc import Callable

import numpy as np
import pytest

from actors.service import WeightsFetcher
from common.config import LearnerConfig, NetworkConfig
from common.lake.env import lake_geometry
from common.network import build_network, load_arrays, state_to_arrays
from common.protocol import wire
from common.runtime import transport
from common.runtime.bad_input import BadInputCounter
from common.runtime.service import Rates, digest
from learner.service import WeightsServer
from learner.update import DQNLearner
from tests.test_fuzz import tiny_lake

HANG_S = 60.0  # bounds a hang only
RUN = "fetch"
NETWORK = NetworkConfig(kind="compact", hidden=16, noisy=False)


def eventually(condition: Callable[[], object], what: str) -> object:
    """Poll ``condition`` until it returns something truthy, and return that; fail naming ``what``."""
    deadline = time.monotonic() + HANG_S
    while not (value := condition()):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)
    return value


@pytest.fixture
def wiring(tmp_path):
    """A learner session with the learner's ``WeightsServer``, an actor session with a running fetcher."""
    from common.lake.env import EnvSettings

    obs_shape = lake_geometry(EnvSettings(map=str(tiny_lake(tmp_path)), n_agents=2)).obs_shape
    port = transport.free_port()
    learner_session = transport.open_session(listen=[transport.endpoint(port)])
    actor_session = transport.open_session(listen=[transport.endpoint(0)], connect=[transport.endpoint(port)])
    assert transport.wait_for_peers(actor_session, 1, timeout=HANG_S)
    service = types.SimpleNamespace(session=learner_session, run=RUN, rates=Rates(),
                                    bad_input=BadInputCounter("learner-0"))
    server = WeightsServer(service, NETWORK.kind, "float16")
    learners = [DQNLearner(NETWORK, LearnerConfig(), obs_shape, seed=seed) for seed in (1, 2)]
    signature = wire.weights_signature(NETWORK.kind, learners[0].weights())
    stop = threading.Event()
    rates = Rates()
    bad = BadInputCounter("actor-0")
    fetcher = WeightsFetcher(actor_session, RUN, stop, rates, signature=signature, bad_input=bad)
    fetcher.start()
    assert transport.wait_matched(server.announcer, HANG_S)  # an announcement before that would go nowhere
    yield types.SimpleNamespace(server=server, learners=learners, fetcher=fetcher, bad=bad, rates=rates,
                                obs_shape=obs_shape, signature=signature)
    stop.set()
    fetcher.join(timeout=HANG_S)
    fetcher.subscriber.undeclare()
    server.close()
    actor_session.close()
    learner_session.close()


def assert_same_tensors(got: dict[str, np.ndarray], expected: dict[str, np.ndarray]) -> None:
    assert sorted(got) == sorted(expected)
    for name in expected:
        a, b = np.asarray(got[name]), np.asarray(expected[name])
        assert (a.dtype, a.shape) == (b.dtype, b.shape), name
        assert a.tobytes() == b.tobytes(), name
    assert digest(got) == digest(expected)


def test_the_fetched_weights_are_the_learners_and_a_newer_version_replaces_an_older_one(wiring):
    server, fetcher = wiring.server, wiring.fetcher
    first, second = wiring.learners
    published = {name: a.copy() for name, a in first.weights(np.float16).items()}
    other = second.weights(np.float16)
    assert any(published[name].tobytes() != other[name].tobytes() for name in published)  # two policies

    server.publish(3, first)
    message = eventually(fetcher.take, "version 3")
    assert message.version == 3 and message.signature == wiring.signature
    assert_same_tensors(message.arrays, published)
    # what the actor loads (float32) and acts with is that network, tensor for tensor
    network = build_network(NETWORK, wiring.obs_shape)
    load_arrays(network, {name: np.asarray(a, dtype=np.float32) for name, a in message.arrays.items()})
    assert_same_tensors(state_to_arrays(network, np.float16), published)
    assert fetcher.take() is None  # handed over once

    server.publish(5, second)  # a newer version replaces it
    message = eventually(fetcher.take, "version 5")
    assert message.version == 5
    assert_same_tensors(message.arrays, other)

    # an older announcement (4) after it is not fetched: the next version taken is 6, with 6's weights
    server.announcer.put(wire.encode(wire.WeightsVersion(4, NETWORK.kind, wiring.signature)))
    server.publish(6, first)
    message = eventually(fetcher.take, "version 6")
    assert message.version == 6
    assert_same_tensors(message.arrays, published)

    # two versions arrive before the actor looks: it takes the newer, once
    server.publish(7, first)
    eventually(lambda: fetcher.have == 7, "version 7 downloaded")
    server.publish(8, second)
    eventually(lambda: fetcher.have == 8, "version 8 downloaded")
    message = fetcher.take()
    assert message is not None and message.version == 8
    assert_same_tensors(message.arrays, other)
    assert fetcher.take() is None
    assert wiring.rates.totals["weights_downloads"] == 5  # one per version it had not got: 3, 5, 6, 7, 8
    assert wiring.bad.total == 0


def test_bad_announcements_and_answers_are_refused_and_counted_and_a_good_version_is_taken_after(wiring):
    server, fetcher, bad = wiring.server, wiring.fetcher, wiring.bad
    first, second = wiring.learners
    server.publish(1, first)
    assert eventually(fetcher.take, "version 1").version == 1  # the control: it serves

    # an announcement of another network (its signature is not the actor's): counted once, not followed
    small = build_network(dataclasses.replace(NETWORK, hidden=8), wiring.obs_shape)
    alien = wire.weights_signature(NETWORK.kind, state_to_arrays(small, np.float16))
    assert alien != wiring.signature
    server.announcer.put(wire.encode(wire.WeightsVersion(9, NETWORK.kind, alien)))
    eventually(lambda: bad.counts.get("weights_version.signature") == 1, "the alien announcement counted")
    # garbage on the announcement key
    before = bad.total
    server.announcer.put(b"\x93not an announcement")
    eventually(lambda: bad.total == before + 1, "the garbage announcement counted")
    assert fetcher.announced == 1

    # a corrupt answer (truncated) to a proper announcement: refused, counted, not handed over
    good = server.encoded
    before = bad.total
    server.encoded = good[: len(good) // 2]
    server.announcer.put(wire.encode(wire.WeightsVersion(10, NETWORK.kind, wiring.signature)))
    eventually(lambda: bad.total > before, "the corrupt answer counted")
    assert fetcher.take() is None and fetcher.have == 1

    # an answer that decodes but is another network's weights: refused as such
    server.encoded = wire.encode(wire.Weights.build(11, NETWORK.kind, state_to_arrays(small, np.float16)))
    server.announcer.put(wire.encode(wire.WeightsVersion(11, NETWORK.kind, wiring.signature)))
    eventually(lambda: bad.counts.get("weights.signature", 0) >= 1, "the other network's weights counted")
    assert fetcher.take() is None and fetcher.have == 1

    # the positive control: the learner's next good version is taken, with its weights
    server.publish(12, second)
    message = eventually(fetcher.take, "version 12 after the bad ones")
    assert message.version == 12 and fetcher.is_alive()
    assert_same_tensors(message.arrays, second.weights(np.float16))
