"""The Rerun viewer for real: ``--rerun serve=PORT`` serves a process's recording live on 127.0.0.1 only, and
``lakefleet view RUN --web`` serves the web viewer and its gRPC relay on 127.0.0.1 and stops, with every
process it started, on SIGTERM. Real processes and sockets on 127.0.0.1 only; the address a socket is bound to
is read from the kernel's socket table (psutil), the protocol from the bytes the port answers with.
"""

from __future__ import annotations

import http.client
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import psutil
import pytest

from common.runtime import transport
from tests.test_fuzz import REPO, tiny_lake, tiny_settings, wait_until

HANG_S = 600.0  # bounds a hang only (a loaded 2-core machine imports torch in minutes)
WEB_PORT, RELAY_PORT = 9090, 9876  # where `lakefleet view --web` serves (docs/viewer.md)
HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes(9)  # the client preface, then an empty SETTINGS frame


def _tree(proc: subprocess.Popen | psutil.Process) -> list[psutil.Process]:
    try:
        root = psutil.Process(proc.pid)
        return [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def _listening(processes: list[psutil.Process]) -> dict[int, set[str]]:
    """port -> the addresses ``processes`` listen on (TCP), from the kernel's table."""
    found: dict[int, set[str]] = {}
    for process in processes:
        try:
            connections = process.net_connections(kind="inet")
        except (psutil.NoSuchProcess, psutil.ZombieProcess):
            continue
        for c in connections:
            if c.status == psutil.CONN_LISTEN:
                found.setdefault(c.laddr.port, set()).add(c.laddr.ip)
    return found


def _anyone_listens(port: int) -> list[str]:
    """Every listening socket on ``port`` on this machine, as ``address (pid)``."""
    return [f"{c.laddr.ip} ({c.pid})" for c in psutil.net_connections(kind="inet")
            if c.status == psutil.CONN_LISTEN and c.laddr.port == port]


def _answers_http2(port: int) -> bool:
    """Whether 127.0.0.1:``port`` speaks HTTP/2, as a gRPC server does: its first frame, after our preface,
    is a SETTINGS frame (type 4)."""
    with socket.create_connection(("127.0.0.1", port), timeout=30) as conn:
        conn.sendall(HTTP2_PREFACE)
        head = b""
        while len(head) < 9:
            chunk = conn.recv(9 - len(head))
            if not chunk:
                return False
            head += chunk
    return head[3] == 0x04


def _get(port: int, path: str = "/") -> tuple[int, str] | None:
    """(status, body) of an HTTP GET on 127.0.0.1:``port``, or None while nothing answers."""
    try:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        conn.request("GET", path)
        response = conn.getresponse()
        return response.status, response.read().decode(errors="replace")
    except OSError:
        return None


def _output(path: Path) -> str:
    return path.read_text(errors="replace")[-3000:] if path.exists() else ""


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.exists() else []


def _gone(processes: list[psutil.Process]) -> bool:
    for process in processes:
        try:
            if process.is_running() and process.status() != psutil.STATUS_ZOMBIE:
                return False
        except psutil.NoSuchProcess:
            continue
    return True


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """``lakefleet train --local --rerun serve=PORT`` until it serves, then stopped with SIGTERM: what its
    sockets were while it ran, and its run directory (with the recording it saved)."""
    tmp = tmp_path_factory.mktemp("served")
    lake = tiny_lake(tmp)
    run_dir, log = tmp / "run", tmp / "train.out"
    port = transport.free_port()
    command = [sys.executable, "-m", "deploy.cli", "train", "--local", "--episodes", "100000", "--out",
               str(run_dir), "--rerun", f"serve={port}", "--rerun-every", "1",
               *(arg for s in tiny_settings(lake) for arg in ("--set", s))]
    with log.open("w") as out:
        proc = subprocess.Popen(command, cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            wait_until(lambda: proc.poll() is not None or port in _listening(_tree(proc)), HANG_S,
                       f"train --local to serve on port {port}")
            assert proc.poll() is None, _output(log)
            seen = {"addresses": _listening(_tree(proc))[port], "http2": _answers_http2(port)}
            # an episode finished: the training loop runs (its SIGTERM handler is installed, the recording has an
            # episode to save)
            metrics = run_dir / "metrics.csv"
            wait_until(lambda: proc.poll() is not None or len(_lines(metrics)) > 1, HANG_S, "the first episode")
            assert proc.poll() is None, _output(log)
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            try:
                seen_code = proc.wait(timeout=HANG_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                seen_code = proc.wait(timeout=30)
    seen.update(code=seen_code, after=_anyone_listens(port), port=port, run_dir=run_dir, log=log)
    return seen


@pytest.mark.slow
def test_rerun_serve_streams_a_process_recording_on_loopback_only(served):
    """``--rerun serve=PORT``: the process listens on PORT at 127.0.0.1 and nowhere else, a gRPC (HTTP/2)
    server answers there, the recording is saved beside it, and SIGTERM ends the process and the server."""
    assert served["addresses"] == {"127.0.0.1"}, served["addresses"]  # not 0.0.0.0, not ::
    assert served["http2"]
    assert served["code"] == 0, _output(served["log"])
    assert served["after"] == [], served["after"]
    assert (served["run_dir"] / "rerun" / "local-0.rrd").stat().st_size > 0


@pytest.mark.slow
def test_view_web_serves_the_viewer_and_its_relay_on_loopback_and_stops_on_sigterm(served, tmp_path):
    """``lakefleet view RUN --web`` on a real recording: an HTTP GET of http://127.0.0.1:9090/ returns the web
    viewer's page, the relay's port answers HTTP/2, both sockets are bound to 127.0.0.1 only, and SIGTERM to
    ``lakefleet view`` ends it and every process it started (no port left listening)."""
    for port in (WEB_PORT, RELAY_PORT):  # the documented ports must be ours to test them
        wait_until(lambda port=port: not _anyone_listens(port), 120, f"port {port} to be free: {_anyone_listens(port)}")
    log = tmp_path / "view.out"
    with log.open("w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "view", str(served["run_dir"]), "--web"],
                                cwd=REPO, stdout=out, stderr=subprocess.STDOUT)
        started: list[psutil.Process] = []
        try:
            wait_until(lambda: proc.poll() is not None or _get(WEB_PORT) is not None, HANG_S,
                       "the web viewer to answer on 127.0.0.1:9090")
            assert proc.poll() is None, _output(log)
            status, page = _get(WEB_PORT)
            assert status == 200 and "<html" in page.lower() and "rerun" in page.lower(), (status, page[:500])
            assert _answers_http2(RELAY_PORT)
            started = _tree(proc)
            listening = _listening(started)
            assert listening.get(WEB_PORT) == {"127.0.0.1"} and listening.get(RELAY_PORT) == {"127.0.0.1"}, listening
            assert len(started) >= 2  # lakefleet and the viewer it runs: what SIGTERM must end
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(timeout=HANG_S)
            wait_until(lambda: _gone(started), HANG_S, "every process `lakefleet view` started to end")
        finally:
            for process in [*started, *_tree(proc)]:  # whatever outlived it (the bug this test is for)
                try:
                    process.kill()
                except psutil.NoSuchProcess:
                    pass
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=30)
    assert code == 0, _output(log)
    assert _anyone_listens(WEB_PORT) == [] and _anyone_listens(RELAY_PORT) == []
    assert "--serve-web --bind 127.0.0.1" in _output(log)
