"""The learner process: samples from the replay shards, trains, sends priorities back, publishes weights.

- A background prefetcher keeps ``distributed.prefetch`` batches ready (``replay.client``: shards are
  picked by their priority mass, weights normalised globally), so an update never waits on the network
  unless replay is not ready (below ``min_fill``) or rate limited (actors lag: the learner waits).
- After each update the new priorities ``|TD|`` go back to the shard owning each item (which adds eps).
- Every ``distributed.weights_every`` updates the weights are published with version = update count
  (monotone): the encoded ``wire.Weights`` (float16 by default) becomes the answer of the queryable
  ``weights/latest`` and a small ``WeightsVersion`` announcement goes out; actors download only when they
  see a newer version (the big message never goes to anybody who did not ask).
- Episodes reported by actors land in ``RUN/metrics.csv`` (the columns of ``train --local``); the
  learner's own rates go to ``RUN/learner.csv``. Checkpoints every ``distributed.checkpoint_every_updates`` updates
  and on shutdown (``RUN/checkpoints``); on start the latest checkpoint is restored.
- Rerun (``--rerun``, ``common.view``): loss, mean Q, mean |TD| every ``RERUN_EVERY`` updates, updates/s,
  weights version and each shard's replay fill every status period under ``learner/``, the reported episodes
  under ``training/episodes/`` (``RUN/rerun/learner-0.rrd``); it also sends the viewer's default layout.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import logging
import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common import view as viz
from common.lake.env import lake_geometry
from common.protocol import wire
from common.runtime import transport
from common.runtime.service import Service, add_service_arguments, digest
from common.runtime.shards import ShardSet
from learner.checkpoint import (
    PolicyKeeper,
    checkpoint_index,
    checkpoint_path,
    load_newest_valid,
    prune_checkpoints,
    save_checkpoint,
)
from learner.joins import JoinDesk
from learner.metrics import MetricsWriter, beta_at
from learner.update import DQNLearner
from replay.client import Prefetcher, PriorityRouter

log = logging.getLogger("lakefleet.learner")
RERUN_EVERY = 10  # updates between two logged losses (a log call is small beside an update, not free)


def resume_report(learner: DQNLearner, path: Path) -> dict[str, float]:
    """What a resume loaded, as status values: the checkpoint's index, the update count, digests of both
    networks' weights and of the random generators, and the optimizer's step (what a test compares with the
    checkpoint file itself)."""
    state = learner.state_dict()
    steps = [float(s["step"]) for s in state["optimizer"]["state"].values() if "step" in s]
    return {"resumed_checkpoint": float(checkpoint_index(path)), "resumed_updates": float(learner.updates),
            "resumed_weights_digest": digest({k: v.cpu().numpy() for k, v in state["online"].items()}),
            "resumed_target_digest": digest({k: v.cpu().numpy() for k, v in state["target"].items()}),
            "resumed_optimizer_step": max(steps, default=0.0),
            "resumed_rng_digest": digest({"torch": state["torch_rng"].numpy(),
                                          "numpy": np.frombuffer(state["numpy_rng"].encode(), dtype=np.uint8)})}


def state_digests(learner: DQNLearner) -> dict[str, float]:
    """Digests (``digest``) of the learner's own state, what its next update starts from: ``online``,
    ``target`` and (when kept) ``averaged`` (each network's weights, by parameter name), ``optimizer`` (Adam's
    moments and steps, named ``<parameter index>.<exp_avg|exp_avg_sq|step>``), ``rng`` (as in
    ``resume_report``). The same digests of a checkpoint file's ``"learner"`` entry are equal when the learner
    holds what that file holds; the status reports them as taken before this process's first update
    (``first_update_<name>_digest``, with ``first_update_from``, the update count it started from)."""
    state = learner.state_dict()
    out = {name: digest({k: v.cpu().numpy() for k, v in state[name].items()})
           for name in ("online", "target", "averaged") if name in state}
    out["optimizer"] = digest({f"{index}.{key}": value.cpu().numpy()
                               for index, entry in state["optimizer"]["state"].items() for key, value in entry.items()})
    out["rng"] = digest({"torch": state["torch_rng"].numpy(),
                         "numpy": np.frombuffer(state["numpy_rng"].encode(), dtype=np.uint8)})
    return out


class WeightsServer:
    """Publishes versioned weights: the encoded ``wire.Weights`` (float16 by default) becomes the answer of
    the queryable ``weights/latest`` and a small ``WeightsVersion`` announcement goes out, so actors download
    only when they see a newer version."""

    def __init__(self, service: Service, network: str, dtype: str) -> None:
        self.service, self.network = service, network
        self.dtype = np.float16 if dtype == "float16" else np.float32
        self.encoded = b""
        self.version = -1
        self.announcer = transport.declare_data_publisher(service.session,
                                                          transport.keys.weights_version(service.run))
        self.queryable = None

    def publish(self, version: int, learner: DQNLearner) -> None:
        started = time.perf_counter()
        message = wire.Weights.build(version, self.network, learner.weights(self.dtype))
        self.encoded = wire.encode(message)
        self.version = version
        self.announcer.put(wire.encode(wire.WeightsVersion(version, message.network, message.signature)))
        self.service.rates.add("weights_publish_s", time.perf_counter() - started)
        self.service.rates.add("weights_bytes", len(self.encoded))
        if self.queryable is None:  # answer queries once there is something to answer with
            self.queryable = transport.declare_responder(
                self.service.session, transport.keys.weights_latest(self.service.run), self.answer)

    def answer(self, payload: bytes) -> bytes:
        """The answer of ``weights/latest``; the query carries no payload, anything else is counted as bad."""
        if payload:
            error = wire.WireError("weights_query", f"expected no payload, got {len(payload)} bytes")
            self.service.bad_input.reject(error)
            raise transport.Refusal(wire.REFUSAL_BAD_REQUEST, str(error))
        return self.encoded

    def close(self) -> None:
        transport.undeclare(self.queryable, self.announcer)


class Checkpointer:
    """``RUN/checkpoints``: restores the newest valid checkpoint at start (skipping damaged ones, said loudly)
    and writes one every ``distributed.checkpoint_every_updates`` updates and at the end. A failed write (a full disk)
    is logged and counted; the previous checkpoints stay and training goes on."""

    def __init__(self, service: Service, keep: int) -> None:
        self.service = service
        self.directory = service.run_dir / "checkpoints"
        self.keep = keep
        self.resumed: dict[str, float] = {}  # what a resume loaded, for the status: proof, not just counters

    def restore(self, learner: DQNLearner, fresh) -> tuple[DQNLearner, dict[str, Any]]:
        """``(the learner to train, the checkpoint's extra dict or {})``; ``fresh()`` builds a clean learner
        when every checkpoint there was is damaged."""
        latest, contents, skipped = load_newest_valid(self.directory, learner)
        for _path, reason in skipped:  # a damaged checkpoint: fall back to an older one rather than crash-loop
            log.error("checkpoint skipped: %s", reason)
            self.service.rates.add("checkpoints_skipped")
        if latest is not None:
            self.resumed = resume_report(learner, latest)
            log.info("resumed from %s at update %d", latest, learner.updates)
            return learner, dict(contents["extra"])
        if skipped:  # none usable: start afresh from a clean learner
            log.error("no usable checkpoint in %s: training starts from scratch", self.directory)
            return fresh(), {}
        return learner, {}

    def save(self, learner: DQNLearner, extra: dict[str, Any]) -> Path | None:
        path = checkpoint_path(self.directory, learner.updates)
        try:
            save_checkpoint(path, learner, extra)
        except (OSError, RuntimeError) as err:  # torch reports a short write as RuntimeError
            log.error("checkpoint %s not written (%s: %s); the previous ones are kept", path, type(err).__name__,
                      err)
            self.service.rates.add("checkpoint_failures")
            return None
        prune_checkpoints(self.directory, self.keep)
        return path


class RatesLog:
    """``RUN/learner.csv``: one row of the learner's rates per status report (``Service.after_report``)."""

    COLUMNS = ("wall_seconds", "updates", "updates_per_s", "samples_per_s", "weights_version", "loss", "mean_q",
               "mean_abs_td", "replay_size", "waiting_s")

    def __init__(self, path: Path) -> None:
        self.file = path.open("a", newline="")
        self.rows = csv.writer(self.file)
        if self.file.tell() == 0:
            self.rows.writerow(self.COLUMNS)

    def write(self, values: dict[str, float]) -> None:
        if self.file.closed:  # the final report comes after close()
            return
        row = {"wall_seconds": round(values.get("run_seconds", 0.0), 3),
               "updates_per_s": round(values.get("updates_per_s", 0.0), 3),
               "samples_per_s": round(values.get("samples_per_s", 0.0), 1),
               "waiting_s": round(values.get("waiting_s", 0.0), 3)}
        self.rows.writerow([row.get(c, values.get(c, "")) for c in self.COLUMNS])
        self.file.flush()

    def close(self) -> None:
        self.file.close()


class LearnerNode:
    """The learner's role, wired to a ``Service``: the training loop (``step``) over its parts, a
    ``Prefetcher`` (batches across the shards), a ``PriorityRouter`` (priorities back), a ``WeightsServer``
    (versioned weights), a ``Checkpointer``, a ``PolicyKeeper``, the episode log (``metrics.csv``), the rates
    log (``learner.csv``) and the ``JoinDesk`` (hosts joining the run)."""

    def __init__(self, service: Service, *, rerun: str = "off") -> None:
        self.service = service
        config = self.config = service.config
        self.recorder = viz.open_recording(rerun, service.run_dir, "learner", 0)
        self.recorder.send_layout(viz.layout(actors=range(config.distributed.actors)))
        viz.name_series(self.recorder, "learner/replay_fill", {k: f"shard {k}" for k in range(config.replay.shards)})
        self.training = viz.TrainingLogger(self.recorder)
        geometry = lake_geometry(config.env)
        self.geometry = geometry
        self.shape = wire.BatchShape.of(geometry, config.env.n_agents)

        def fresh() -> DQNLearner:
            return DQNLearner.from_config(config, geometry)

        # The run's training clock (metrics.csv's wall_seconds, the kept policies' minutes) goes on from the
        # last report after a restart, so a killed learner neither restarts its minutes nor overwrites the
        # policies it kept; the seconds it was down are not counted.
        self.started = time.monotonic() - float(service.previous.get("run_seconds", 0.0))
        self.keeper = PolicyKeeper(service.run_dir / "policies", config.keep_every_minutes, self.started)
        self.checkpoints = Checkpointer(service, config.keep_checkpoints)
        self.learner, extra = self.checkpoints.restore(fresh(), fresh)
        # digests of the state this process's first update starts from (``state_digests``), taken on the learner
        # that makes it: what a resume is proven by, beside what it loaded (``Checkpointer.resumed``)
        self.first_update: dict[str, float] = {}
        # After a crash the model resumes from its last checkpoint, but the update count and the weights
        # version it reports and publishes continue from the last report: they never go backwards.
        previous = service.previous
        self.offset = max(0, int(previous.get("updates", 0)) - self.learner.updates)
        self.episodes = max(int(extra.get("episodes", 0)), int(previous.get("episodes", 0)))
        self._last_rates = (self.started, self.updates)  # (time, updates) at the last report, for Rerun
        run, session = service.run, service.session
        # what the zenoh callbacks below touch exists before the first of them can come
        self.prefetcher: Prefetcher | None = None
        self.episode_lock = threading.Lock()
        self.last = None
        self.metrics = MetricsWriter(service.run_dir / "metrics.csv")
        self.rates_log = RatesLog(service.run_dir / "learner.csv")
        self.priorities = PriorityRouter(service)
        self.shards = ShardSet(session, run, config.replay.shards, on_change=self._shard_changed)
        self.joins = JoinDesk(service.run_dir, service.run, config, service.bad_input)
        self.join_queryable = transport.declare_responder(session, transport.keys.join(run), self.joins.answer)
        self.weights = WeightsServer(service, config.network.kind, config.distributed.weights_dtype)
        self.weights.publish(self.updates, self.learner)
        self.episode_sub = transport.subscribe(session, transport.keys.episodes_all(run), self.on_episode)
        # the shards' own reports keep every shard's mass known, also one the sampler marked empty earlier
        self.shard_status_sub = transport.subscribe(session, f"{transport.keys.run(run)}/status/replay/*",
                                                    self.on_shard_status)
        self.prefetcher = Prefetcher(session, run, self.shards, config.learner.batch_size,
                                     lambda: beta_at(self.progress, config), config.distributed.prefetch,
                                     service.stop, service.rates, seed=config.seed, shape=self.shape)
        self.prefetcher.start()
        service.extra_status = self.status
        service.after_report.append(self.rates_log.write)

    @property
    def progress(self) -> float:
        return min(1.0, self.episodes / self.config.episodes)

    @property
    def updates(self) -> int:
        """Updates made in this run, crashes included (monotone); also the weights version."""
        return self.learner.updates + self.offset

    def on_shard_status(self, _key: str, payload: bytes) -> None:
        try:
            message = wire.decode(payload, wire.Status)
        except wire.WireError as err:
            self.service.bad_input.reject(err)
            return
        if self.prefetcher is not None:  # reports may come in before it exists
            values = message.values
            self.prefetcher.heard(message.id, float(values.get("total_priority", 0.0)), int(values.get("size", 0)))

    def on_episode(self, key: str, payload: bytes) -> None:
        try:
            message = wire.decode(payload, wire.EpisodeReport)
        except wire.WireError as err:
            self.service.bad_input.reject(err)
            return
        values = message.as_floats()
        with self.episode_lock:
            self.episodes += 1
            row = dict(values)
            row.update(episode=self.episodes, updates=self.updates,
                       wall_seconds=round(time.monotonic() - self.started, 3),
                       loss=getattr(self.last, "loss", float("nan")), mean_q=getattr(self.last, "mean_q", float("nan")))
            self.metrics.write(row)
            self.training.episode(row["updates"], values, wall_s=row["wall_seconds"])
        self.service.rates.add("episodes")

    def step(self) -> None:
        """One update: a prefetched batch, the loss, the priorities back; then weights, checkpoints and kept
        policies when their period comes."""
        started = time.monotonic()
        try:
            batch = self.prefetcher.ready.get(timeout=0.1)
        except queue.Empty:
            return
        finally:  # batch_wait_s_per_s: the share of the learner's time spent waiting for a batch
            self.service.rates.add("batch_wait_s", time.monotonic() - started)
        learner = self.learner
        if not self.first_update:
            self.first_update = {f"first_update_{k}_digest": v for k, v in state_digests(learner).items()}
            self.first_update["first_update_from"] = float(learner.updates)
        result = learner.update_from_batch(self.geometry, batch.transitions, batch.weights)
        self.last = result
        self.service.rates.add("updates")
        self.priorities.send(batch, result.abs_td)
        updates = self.updates
        if self.training and updates % RERUN_EVERY == 0:
            self.training.log(updates, time.monotonic() - self.started,
                              {"loss": result.loss, "mean_q": result.mean_q, "mean_abs_td": result.mean_abs_td})
        if updates % self.config.distributed.weights_every == 0:
            self.weights.publish(updates, self.learner)
        if updates % self.config.distributed.checkpoint_every_updates == 0:
            self.checkpoint()
        self.keeper.maybe_keep(self.learner, time.monotonic(), {"config": dataclasses.asdict(self.config),
                                                                 "episodes": self.episodes})

    def _shard_changed(self, shard: int, added: bool) -> None:
        if self.prefetcher is not None:  # tokens already up are reported before it exists
            self.prefetcher.follow(shard, added)

    def checkpoint(self) -> Path | None:
        return self.checkpoints.save(self.learner, {"episodes": self.episodes,
                                                    "config": dataclasses.asdict(self.config)})

    def status(self) -> dict[str, float]:
        """This period's values for the status report (no side effects but the rates' clock and the Rerun
        curves; ``RatesLog`` writes ``learner.csv`` from the report)."""
        now = time.monotonic()
        dt = max(now - self._last_rates[0], 1e-9)
        updates_rate = (self.updates - self._last_rates[1]) / dt
        self._last_rates = (now, self.updates)
        values = {"updates": self.updates, "weights_version": self.weights.version, "run_seconds": now - self.started,
                  "episodes": self.episodes, "replay_size": sum(self.prefetcher.sizes.values()),
                  "waiting_s": self.prefetcher.waiting_s, "prefetched": self.prefetcher.ready.qsize(),
                  "shards_in_rotation": len(self.shards), "hosts_joined": self.joins.joined}
        if self.last is not None:
            values.update(loss=self.last.loss, mean_q=self.last.mean_q, mean_abs_td=self.last.mean_abs_td)
        values.update(self.checkpoints.resumed)
        values.update(self.first_update)
        capacity = self.config.replay.capacity / self.config.replay.shards
        self.training.log(self.updates, now - self.started,
                          {"updates_per_s": updates_rate, "weights_version": self.weights.version,
                           **{f"replay_fill/{k}": size / capacity for k, size in self.prefetcher.sizes.items()}})
        return values

    def close(self) -> None:
        self.prefetcher.join(timeout=2.0)
        self.checkpoint()
        self.shards.close()
        self.weights.close()
        self.priorities.close()
        transport.undeclare(self.join_queryable, self.episode_sub, self.shard_status_sub)
        self.metrics.close()
        self.rates_log.close()
        self.recorder.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lakefleet learner", description="the learner process")
    add_service_arguments(parser)
    parser.add_argument("--device", help="torch device (overrides learner.device)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    viz.add_rerun_arguments(parser, every=False)
    args = parser.parse_args(argv)
    if args.device:
        args.set = [*args.set, f'learner.device="{args.device}"']
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)
    torch.set_num_threads(args.threads)
    service = Service("learner", 0, args)
    node = LearnerNode(service, rerun=args.rerun)
    try:
        service.loop(node.step)
    finally:
        node.close()
        service.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
