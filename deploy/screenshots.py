"""``python -m deploy.screenshots`` (``make docs``): the viewer screenshots and figures in ``docs/``, remade.

It records what a new user sees, with the commands a user runs, then photographs Rerun's web viewer:

1. ``lakefleet train --local`` for ``--train-seconds`` (90) with ``--rerun save``: the training, diagnostics
   and actor tabs (``viewer-training.png``, ``viewer-diagnostics.png``, ``viewer-actor.png``);
2. ``lakefleet evaluate`` of greedy, random safe search and the shipped policy on the first ``--missions``
   (3) default missions with ``--rerun save``: a scenario tab, every policy side by side with the summary
   table (``viewer-evaluation.png``), and the evaluation's own figures (``paths.png``, ``curves.png``).

The viewer opens a file at its end, where a mission's map is finished and an actor's newest episode may have
just begun (step 0: an empty map): the actor tab is shot from a copy cut halfway through the last episode the
file finishes (``rerun rrd split`` on the ``step`` timeline, then ``rerun rrd merge`` with the run's layout:
a split keeps the data, not the layout), so that it shows boats under way.

The photographs are taken by a screenshot tool: a program called as ``TOOL OUT_PREFIX FILE.rrd --wait S
--shots 1 --size WxH [--click X,Y]`` that serves the files with ``rerun --serve-web`` and shoots headless
Chromium (the development machines have one as ``../shared/tools/rerun-screenshot``; ``--tool`` names it).
The viewer is a canvas, so tabs are clicked by position: the positions below are those of a 1600x900 window.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

SIZE = "1600x900"
TABS = {"viewer-training.png": None, "viewer-diagnostics.png": "130,50", "viewer-actor.png": "231,50"}


def _run(command: list[str], log: Path) -> None:
    print("$ lakefleet " + " ".join(command[3:]), flush=True)
    with log.open("w") as out:
        code = subprocess.call(command, stdout=out, stderr=subprocess.STDOUT)
    if code != 0:
        raise SystemExit(f"failed (exit {code}); see {log}")


def _shoot(tool: str, recording: Path, out: Path, click: str | None, wait: float) -> None:
    with tempfile.TemporaryDirectory() as scratch:
        prefix = Path(scratch) / "shot"
        command = [tool, str(prefix), str(recording), "--wait", str(wait), "--shots", "1", "--size", SIZE]
        if click:
            command += ["--click", click]
        env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
        subprocess.run(command, check=True, env=env, stdout=subprocess.DEVNULL)
        shutil.copy(Path(scratch) / ("shot_click1.png" if click else "shot_01.png"), out)
    print(f"wrote {out}", flush=True)


def _cut_mid_episode(recording: Path, summary: str, scratch: Path, blueprint) -> Path:
    """A copy of ``recording`` that ends halfway through the last episode of ``summary`` (an episode logger's
    ``.../summary`` entity, one row at each finished episode's last ``step``), with ``blueprint`` (the layout the
    recording sent: a split keeps the recording's data, not its layout) merged back in."""
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a file without a footer is read by a whole-file scan
        ends = sorted(step for chunk in RrdReader(recording).stream()
                      if chunk.entity_path.lstrip("/") == summary and not chunk.is_static
                      for step in chunk.to_record_batch().column("step").to_pylist())
    if not ends:
        return recording  # no finished episode: the file as it is
    start = ends[-2] + 1 if len(ends) > 1 else 0
    cut = (start + ends[-1]) // 2 + 1
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent)) or "rerun"
    scratch.mkdir(parents=True, exist_ok=True)
    subprocess.run([rerun, "rrd", "split", "--output-dir", str(scratch), "--timeline", "step", "--time", str(cut),
                    str(recording)], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    after = f"{recording.stem}_{cut}__"  # the part from `cut` on
    (before,) = [f for f in scratch.glob(f"{recording.stem}_*.rrd") if not f.name.startswith(after)]
    layout = scratch / "layout.rbl"
    blueprint.save("lakefleet", str(layout))
    merged = scratch / f"{recording.stem}-cut.rrd"  # one file: the viewer takes the layout only from the same file
    with merged.open("wb") as out:
        subprocess.run([rerun, "rrd", "merge", str(before), str(layout)], check=True, stdout=out,
                       stderr=subprocess.DEVNULL)
    return merged


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.screenshots", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs", help="where the images go (docs)")
    parser.add_argument("--tool", default="../shared/tools/rerun-screenshot", help="the screenshot tool")
    parser.add_argument("--train-seconds", type=float, default=90.0)
    parser.add_argument("--missions", type=int, default=3)
    parser.add_argument("--wait", type=float, default=120.0, help="seconds the viewer gets to load (120)")
    args = parser.parse_args(argv)
    if shutil.which(args.tool) is None and not Path(args.tool).is_file():
        raise SystemExit(f"--tool: {args.tool} not found (a screenshot tool; see this module's docstring)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lakefleet = [sys.executable, "-m", "deploy.cli"]
    with tempfile.TemporaryDirectory(prefix="lakefleet-docs-") as work:
        train, evaluate = Path(work) / "train", Path(work) / "evaluate"
        _run([*lakefleet, "train", "--local", "--network", "compact", "--max-seconds", str(args.train_seconds),
              "--rerun", "save", "--rerun-every", "2", "--out", str(train)], Path(work) / "train.log")
        _run([*lakefleet, "evaluate", "--policies", "greedy,rss,drl:pretrained", "--limit", str(args.missions),
              "--rerun", "save", "--out", str(evaluate)], Path(work) / "evaluate.log")
        from common import view as viz

        actor = _cut_mid_episode(train / "rerun" / "local-0.rrd", "actors/0/episode/summary", Path(work) / "cut-train",
                                 viz.layout(actors=[0], distributed=False))
        for name, click in TABS.items():
            _shoot(args.tool, actor if name == "viewer-actor.png" else train / "rerun" / "local-0.rrd", out / name,
                   click, args.wait)
        # the missions whole: their final maps side by side, as the paper's Fig. 15
        _shoot(args.tool, evaluate / "rerun" / "evaluate-0.rrd", out / "viewer-evaluation.png", None, args.wait)
        for figure in ("paths.png", "curves.png"):
            shutil.copy(evaluate / figure, out / f"evaluation-{figure}")
            print(f"wrote {out / f'evaluation-{figure}'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
