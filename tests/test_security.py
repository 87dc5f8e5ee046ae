"""Who may join a run: 127.0.0.1 by default; any other endpoint only when asked for (``allow_remote``), and
then with zenoh user/password authentication from a file, or an explicit ``insecure``.

The sessions here use 127.0.0.2: a loopback address (nothing outside the machine reaches it) that the rule
still counts as "not 127.0.0.1", so the authenticated path runs without a second host. ``test_hosts.py``
runs it across two network namespaces.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from common.runtime import transport

REPO = Path(__file__).resolve().parents[1]
OTHER_LOOPBACK = "127.0.0.2"
KEY = "lakefleet/sec/data"


def auth_file(directory: Path, name: str, *lines: str) -> Path:
    path = directory / name
    path.write_text("\n".join(lines) + "\n")
    path.chmod(0o600)
    return path


@pytest.mark.parametrize(("listen", "connect"), [
    ([f"tcp/{OTHER_LOOPBACK}:0"], None),
    (["tcp/0.0.0.0:7461"], None),
    ([transport.endpoint(0)], ["tcp/10.213.0.1:7461"]),
    ([transport.endpoint(0)], ["tls/10.213.0.1:7461"]),
])
def test_a_remote_endpoint_without_auth_is_refused_with_a_clear_message(listen, connect):
    with pytest.raises(ValueError, match="need Zenoh authentication") as refused:
        transport.session_config(listen, connect, allow_remote=True)
    assert "--auth-file" in str(refused.value) and "--insecure" in str(refused.value)
    assert ("listen" if listen[0] != transport.endpoint(0) else "connect") in str(refused.value)


def test_insecure_opts_out_explicitly_and_loopback_needs_nothing(tmp_path):
    config = transport.session_config([f"tcp/{OTHER_LOOPBACK}:0"], allow_remote=True, insecure=True)
    assert '"user":null' in config.get_json("transport/auth/usrpwd").replace(" ", "")
    transport.session_config([transport.endpoint(0)], [transport.endpoint(7461)])  # the default: no auth asked


def test_the_auth_file_becomes_zenoh_usrpwd_with_the_first_entry_as_credentials(tmp_path):
    path = auth_file(tmp_path, "auth", "alice:first-secret", "bob:second-secret")
    config = transport.session_config([f"tcp/{OTHER_LOOPBACK}:0"], allow_remote=True, auth_file=path)
    usrpwd = config.get_json("transport/auth/usrpwd")
    assert '"alice"' in usrpwd and "first-secret" in usrpwd and str(path.resolve()) in usrpwd
    # on loopback too, when given
    assert '"alice"' in transport.session_config([transport.endpoint(0)], auth_file=path).get_json("transport/auth")


@pytest.mark.parametrize(("lines", "problem"), [
    (("alice:pw", "bob"), "line 2"),
    (("alice:",), "line 1"),
    ((":hunter2",), "line 1"),
    (("", "   "), "no user:password line"),
])
def test_a_bad_auth_file_is_refused_naming_the_line_and_never_the_password(tmp_path, lines, problem):
    path = auth_file(tmp_path, "auth", *lines)
    with pytest.raises(ValueError, match=problem) as refused:
        transport.read_auth_file(path)
    assert str(path) in str(refused.value) and "hunter2" not in str(refused.value) and "pw" not in str(refused.value)


def test_a_missing_auth_file_is_refused(tmp_path):
    with pytest.raises(ValueError, match="cannot read"):
        transport.session_config([f"tcp/{OTHER_LOOPBACK}:0"], allow_remote=True, auth_file=tmp_path / "nope")


def test_a_role_refuses_to_start_on_a_remote_endpoint_without_auth(tmp_path):
    (tmp_path / "config.toml").write_text("")  # a run directory (defaults): the endpoint is what is refused
    result = subprocess.run([sys.executable, "-m", "deploy.cli", "replay", "--run-dir", str(tmp_path), "--shard", "0",
                             "--listen", f"tcp/{OTHER_LOOPBACK}:0", "--allow-remote"],
                            cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode != 0
    assert "need Zenoh authentication" in result.stderr and "--auth-file" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


# ----------------------------------------------------------------------------------------------------------
# Authenticated sessions


@pytest.fixture
def authenticated_listener(tmp_path) -> Iterator[tuple[zenoh.Session, int, list[bytes], Path]]:
    """A session on 127.0.0.2 that accepts alice and bob, counting what arrives on ``KEY``."""
    port = transport.free_port()
    accepted = auth_file(tmp_path, "run-auth", "alice:s3cret-a", "bob:s3cret-b")
    session = transport.open_session([f"tcp/{OTHER_LOOPBACK}:{port}"], allow_remote=True, auth_file=accepted)
    received: list[bytes] = []
    lock = threading.Lock()

    def on_payload(_key: str, payload: bytes) -> None:
        with lock:
            received.append(payload)

    entities = [transport.subscribe(session, KEY, on_payload),
                transport.declare_responder(session, KEY + "/ask", lambda payload: b"answer:" + payload)]
    try:
        yield session, port, received, tmp_path
    finally:
        for entity in entities:
            entity.undeclare()
        session.close()


def _client(port: int, **auth) -> zenoh.Session:
    return transport.open_session([f"tcp/{OTHER_LOOPBACK}:0"], [f"tcp/{OTHER_LOOPBACK}:{port}"], allow_remote=True,
                                  **auth)


def test_sessions_with_the_auth_file_authenticate_and_exchange_data(authenticated_listener):
    listener, port, received, directory = authenticated_listener
    # bob's host has its own copy of the file, with bob first
    client = _client(port, auth_file=auth_file(directory, "bob-auth", "bob:s3cret-b", "alice:s3cret-a"))
    try:
        assert transport.wait_for_peers(client, 1, timeout=10)
        publisher = transport.declare_data_publisher(client, KEY)
        assert transport.wait_matched(publisher, 10)
        publisher.put(b"from bob")
        assert transport.query_one(client, KEY + "/ask", b"q") == b"answer:q"
        deadline = time.monotonic() + 5
        while not received and time.monotonic() < deadline:
            time.sleep(0.02)
        assert received == [b"from bob"]
    finally:
        client.close()


@pytest.mark.parametrize("who", ["wrong password", "unknown user", "no credentials"])
def test_a_session_without_valid_credentials_cannot_exchange_data(authenticated_listener, who):
    listener, port, received, directory = authenticated_listener
    auth = {"wrong password": {"auth_file": auth_file(directory, "bad", "bob:guessed")},
            "unknown user": {"auth_file": auth_file(directory, "bad", "mallory:s3cret-b")},
            "no credentials": {"insecure": True}}[who]
    intruder = _client(port, **auth)
    heard: list[bytes] = []
    sub = transport.subscribe(intruder, KEY, lambda _k, payload: heard.append(payload))
    try:
        assert not transport.wait_for_peers(intruder, 1, timeout=3.0)
        assert listener.info.peers_zid() == []
        intruder.put(KEY, b"intruder", congestion_control=zenoh.CongestionControl.BLOCK)
        with pytest.raises(TimeoutError):
            transport.query_one(intruder, KEY + "/ask", b"q", timeout=1.0)
        transport.put(listener, KEY, b"for members only")
        time.sleep(0.5)
        # each side hears only its own put (zenoh delivers locally too), nothing crossed
        assert received == [b"for members only"] and heard == [b"intruder"]
    finally:
        sub.undeclare()
        intruder.close()
