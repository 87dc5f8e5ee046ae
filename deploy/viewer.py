"""Rerun for ``lakefleet up`` and ``lakefleet view``: the one server or viewer a stack streams to
(``plan_stack``, ``spawn_viewer``) and opening a run's recording (``view``). What the processes log, and how,
is ``common.view``.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import sys
from pathlib import Path

from common.view import (
    RerunMode,
    check_display,
    has_display,
    live_url,
    parse_mode,
    pick_port,
    recording_id_for,
)

# ----------------------------------------------------------------------------------------------------------
# The stack under ``lakefleet up``


@dataclasses.dataclass(frozen=True)
class StackPlan:
    """How ``up`` wires Rerun: the mode every process gets, and the one server, if any."""

    child_mode: str  # the ``--rerun`` value of the learner and actors
    server_command: str | None = None  # a supervisord program ``rerun`` (serve)
    spawn_port: int | None = None  # the launcher spawns a viewer on this port (spawn)
    url: str | None = None  # where viewers join

    def describe(self) -> str:
        mode = parse_mode(self.child_mode)
        if mode.kind == "off":
            return "rerun: off"
        text = "rerun: every process saves RUN/rerun/<role>-<index>.rrd (lakefleet view RUN)"
        if self.url:
            text += f"; live at {self.url} (rerun --connect {self.url})"
        return text


def plan_stack(mode: str | RerunMode, python: str = sys.executable) -> StackPlan:
    """``serve``: a supervisord program ``rerun`` (a headless gRPC server bound to 127.0.0.1, 1 GiB buffer
    for viewers that join late) and every process ``connect``s to it; ``spawn``: the launcher starts a viewer
    (``spawn_viewer``) and every process connects to it; other modes pass through unchanged."""
    parsed = parse_mode(mode)
    if parsed.kind == "serve":
        port = parsed.port or pick_port()
        command = f"{server_executable(python)} --serve-grpc --bind 127.0.0.1 --port {port} --server-memory-limit 1GiB"
        return StackPlan(f"connect={live_url(port)}", server_command=command, url=live_url(port))
    if parsed.kind == "spawn":
        check_display()
        port = parsed.port or pick_port()
        return StackPlan(f"connect={live_url(port)}", spawn_port=port, url=live_url(port))
    return StackPlan(str(parsed), url=parsed.url)


def server_executable(python: str = sys.executable) -> str:
    """The Rerun binary itself when it is found (``python -m rerun`` runs it as a child process, which a
    SIGTERM to the wrapper would leave behind), else ``python -m rerun``."""
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin and sys.platform != "darwin" and "RERUN_CLI_PATH" not in os.environ:
        binary = Path(spec.origin).parent / ("rerun.exe" if sys.platform == "win32" else "rerun")
        if binary.exists():
            return str(binary)
    return f"{python} -m rerun"


def spawn_viewer(port: int) -> None:
    """Start a Rerun viewer listening on ``port`` (returns once it listens; it outlives the caller)."""
    import rerun as rr

    check_display()
    rr.spawn(port=port, connect=False, hide_welcome_screen=True)


# ----------------------------------------------------------------------------------------------------------
# Viewing


def recording_files(run_dir: str | Path) -> list[Path]:
    return sorted((Path(run_dir) / "rerun").glob("*.rrd"))


def view_command(run_dir: str | Path, web: bool = False) -> list[str]:
    """The command that opens a run's recording (every process's file: the viewer merges them)."""
    files = recording_files(run_dir)
    if not files:
        raise ValueError(f"RUN: no Rerun recording in {Path(run_dir) / 'rerun'} (was the run started with "
                         "--rerun off?)")
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent))
    base = [rerun] if rerun else [sys.executable, "-m", "rerun"]
    return [*base, *(["--serve-web", "--bind", "127.0.0.1"] if web else []), *map(str, files)]


def view(run_dir: str | Path, *, web: bool = False, dry_run: bool = False) -> int:
    """``lakefleet view RUN``: open the run's recording in the Rerun viewer (``web``: serve the web viewer on
    http://127.0.0.1:9090 instead, for a machine without a display)."""
    import shlex

    command = view_command(run_dir, web)
    files = recording_files(run_dir)
    print(f"lakefleet view: {len(files)} file(s) of recording {recording_id_for(run_dir)!r}: "
          + ", ".join(f.name for f in files))
    if dry_run:
        print(shlex.join(command))
        return 0
    if not web and not has_display():
        print("no display here: the viewer needs one. Copy RUN/rerun to a machine with a display and run\n"
              f"  {shlex.join(['rerun', *[str(f) for f in files]])}\n"
              "or serve the web viewer from here (then open http://127.0.0.1:9090, through ssh -L 9090:127.0.0.1:9090 "
              "-L 9876:127.0.0.1:9876):\n"
              f"  lakefleet view {shlex.quote(str(run_dir))} --web")
        return 1
    print(shlex.join(command))
    return run_viewer(command)


STOP_WAIT_S = 10.0  # how long a stopped viewer's processes get to exit before they are killed


def run_viewer(command: list[str]) -> int:
    """Run ``command`` (``view_command``) until it exits, in a process group of its own; SIGTERM, SIGINT or
    SIGHUP to this process stop the whole group (``rerun`` is a Python wrapper that runs the binary as its
    child: a signal to this process alone, or to the wrapper alone, would leave the binary serving on its
    ports). Returns the viewer's exit status, or 0 when it was stopped so."""
    import signal
    import subprocess
    import time

    proc = subprocess.Popen(command, start_new_session=True)
    stopped: list[int] = []

    def stop(signum: int, _frame: object) -> None:
        stopped.append(signum)
        try:
            os.killpg(proc.pid, signal.SIGINT if signum == signal.SIGINT else signal.SIGTERM)
        except ProcessLookupError:
            pass

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
    try:
        code = proc.wait()
        deadline = time.monotonic() + STOP_WAIT_S
        while True:  # the wrapper has exited: the binary (same group) goes with it
            try:
                os.killpg(proc.pid, signal.SIGKILL if time.monotonic() > deadline else 0)
            except (ProcessLookupError, PermissionError):
                break
            if time.monotonic() > deadline + 1.0:  # only zombies left: nothing that serves
                break
            time.sleep(0.1)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0 if stopped else code
