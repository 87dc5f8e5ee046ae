"""The view layer: a run's Rerun recording, its episodes and its layout (imported as ``viz``).


Where it goes (``--rerun MODE`` on ``lakefleet up``, ``train --local`` and ``evaluate``):

    off             nothing is logged and no file is created
    save            (default) every process writes its own ``RUN/rerun/<role>-<index>.rrd`` (headless, servers)
    serve[=PORT]    save, and stream live through one Rerun gRPC server that viewers can join at any time
                    (it replays what it holds, up to 1 GiB): ``rerun --connect rerun+http://127.0.0.1:PORT/proxy``
    connect=URL     save, and stream live to a viewer or server already listening at ``URL``
                    (``rerun+http://HOST:PORT/proxy``)
    spawn           save, and stream live to a viewer started on this machine (needs a display)

Every process of a run logs with application id ``lakefleet`` and recording id = the run directory's name, so
the viewer merges the files (or live streams) of all the processes of one run into one recording. A process
restarted by supervisord writes ``<role>-<index>.1.rrd`` (then ``.2``...) instead of overwriting its file.
Under ``lakefleet up``, ``serve`` and ``spawn`` are one server for the whole stack (``plan_stack``): a
supervisord program ``rerun`` (``serve``) or a viewer the launcher spawns (``spawn``); every process connects to
it. ``train --local`` and ``evaluate`` serve from their own process. Default port 9876 (a free one if taken).

What is logged (timelines: ``step``, ``episode``, ``update``, ``elapsed``, and ``log_time`` = wall clock, the one
timeline every entity has)::

    actors/<id>/episode/            one episode in every E of each actor's lake 0 (``record_episodes``)
        nav                         static image: water blue, land brown
        ground_truth                image per episode (blue = low, red = high; z-scored field)
        uncertainty                 image per step (viridis: yellow = 1, the prior; dark = sampled; land grey)
        (the prefix itself)         static annotation context: class id k = "boat k" in its colour
        boats                       points per step, one colour per boat (class id = boat), at the centre of
                                    its cell; boat_outlines: a black disc under each, so a boat stands out
        paths                       line strips per step: each boat's path so far (lighter, thinner, translucent)
        starts                      squares per episode (at its step 0): each boat's start cell
        legend/                     static, drawn beside the map in the same view: ``boats`` (each colour
                                    with its name, and the start square), ``uncertainty`` and ``ground_truth``
                                    (a vertical colour bar with tick labels)
        reward/<boat>               per-boat reward per step
        mean_uncertainty            the map's mean over the whole grid per step (the paper's U)
        summary                     text line per episode: return, length, collisions, final_uncertainty
    learner/                        loss, mean_q, mean_abs_td, updates_per_s, weights_version, replay_fill/<shard>
    training/episodes/              reward, final_uncertainty, collisions, length of every episode actors report
    evaluation/<policy>/<scenario>/ the layout of an episode, one per mission (``log_mission``)
    evaluation/summary              the summary table (markdown)

``step`` is the logger's own step count: an actor's sampled episodes follow each other on it without gaps
(episode k starts where the previous sampled one ended), so following the newest data shows the running
episode; an evaluation mission starts at 0. ``episode`` is the actor's episode index (or the scenario index).

Cost: Rerun encodes and writes on its own threads, but building the arrays of each ``rr.log`` call is the
caller's work, and an image, points and line strips per step would be several calls a step. Episodes are
therefore buffered in numpy and sent as columns (``send_columns``: ~8 calls per ``flush_every`` steps, a live
viewer lags at most that many steps), so that an actor logging one episode in ``every`` keeps nearly all of
its env-steps/s (``lakefleet bench viz`` measures it; docs/benchmarks.md). No decimation within an episode:
not needed at that cost (a path longer than ``PATH_POINTS`` is drawn thinned).
"""

from common.view.episodes import *  # noqa: F403
from common.view.layout import *  # noqa: F403
from common.view.recording import *  # noqa: F403
