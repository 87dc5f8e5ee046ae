"""Zenoh sessions, the key-expression layout, and the few helpers every process uses to talk.

Key layout: ``common.protocol.keys`` (its docstring has the table of every key, who puts it and what travels).
Payloads are ``common.protocol.wire`` messages.

A subscriber on ``lakefleet/<run>/weights`` does not see ``weights/latest`` or ``weights/version`` (key
expressions match whole chunks); ``keys.status_all(run)`` and ``keys.alive_all(run)`` are the wildcards.

Sessions (``open_session``): peer mode, loopback TCP only (an endpoint elsewhere is refused unless
``allow_remote=True``), multicast scouting off (it would send UDP multicast on every interface). Gossip
scouting is ON: in peer mode a peer does not forward traffic between two others, so with gossip off every
pair of processes that talk would need an explicit ``connect``. With it on, each process connects to one
seed (say the launcher's or the learner's ``tcp/127.0.0.1:DEFAULT_PORT``), learns the other peers' listening
endpoints from it and connects to them directly; the endpoints exchanged are the loopback ones each process
listens on (``endpoint(0)`` lets the OS pick a port). A connect endpoint that is not up yet is retried in
the background, so start order does not matter.

Security. By default every endpoint is on 127.0.0.1, which nothing outside the machine can reach. Any other
endpoint (listen or connect, ``0.0.0.0``, a LAN address, ``127.0.0.2``, a non-TCP locator) is an explicit
choice, ``allow_remote=True`` (``--allow-remote``), and then also needs Zenoh's user/password
authentication, ``auth_file=PATH`` (``--auth-file PATH``), or the explicit ``insecure=True``
(``--insecure``) to go without; otherwise ``session_config`` refuses with a message saying so. The auth
file is zenoh's ``transport/auth/usrpwd`` dictionary: one ``user:password`` per line (no comments, no
empty user or password). Every process of a run uses the same file: it authenticates as the file's FIRST
entry and accepts a peer that presents any entry, so a host can be given its own line and revoked by
deleting it. The password travels to zenoh inside the process (never on a command line); on the wire the
opener proves it with an HMAC of a fresh nonce. A peer with a wrong or missing password is refused while
the link opens (no data, no declarations reach it; zenoh keeps retrying in the background). User/password
authenticates links, it does not encrypt them: across an untrusted network add TLS or a VPN. Keep the
file private (``chmod 600``); a file others can read is used but logged as a warning.

Fork: zenoh runs its own threads, which a forked child does not get. Open sessions after the process has
started (in ``main()``), never before a fork; a child of ``fork`` cannot open one once its parent had
(``open_session`` raises). Start worker processes with ``subprocess`` or the ``spawn`` context.

Data goes out with ``CongestionControl.BLOCK`` and reliable reliability: zenoh's default, ``DROP``, silently
throws away messages when a queue is full, which large puts hit first. Queries (``query_one``) ask for BLOCK
too, and the replies follow the query's QoS. A BLOCK put that waits longer than zenoh's ``wait_before_close``
closes the link, and what was queued on it is lost. Zenoh's default, 5 s, is shorter than a shard may
take no inserts (a snapshot of a big store, a stalled learner holding a rate-limited shard), and a flood
against a shard stalled past it loses what the senders had queued (``tests/test_flood.py``). So it is
``BLOCK_WAIT_BEFORE_CLOSE_S`` here. The price: zenoh 1.10 does not wake a put blocked on a link that died
(lease expiry after a network cut longer than the 10 s lease) before that time is up, so a blocked sender
may go on waiting after the link is back. Peers learnt by gossip are not re-dialled after their link closed;
endpoints in ``connect`` are retried for ever, so on other hosts list the shards there too (deploy/README.md).

Bytes: ``ZBytes`` does not expose the buffer protocol, so getting Python bytes costs one copy;
``payload_bytes`` uses ``ZBytes.to_bytes``, a memcpy, many times faster than ``bytes(zbytes)``. Pass
Python ``bytes`` to ``put`` (one copy into zenoh). Zenoh's shared-memory transport is OFF (``SHARED_MEMORY``):
between processes of one idle machine it is faster than TCP, but on a machine whose cores are oversubscribed
its watchdog overran ("Watchdog Confirmator: timer overrun") and messages went missing without any error at
the API, while TCP alone delivered every one.
"""

from __future__ import annotations

import json
import logging
import os
import re
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from common.protocol import codec, wire
from common.protocol.keys import keys

DEFAULT_PORT = 7461  # not zenohd's 7447, so a router on the same machine does not collide
LOOPBACK = "127.0.0.1"
QUERY_TIMEOUT_S = 5.0
BLOCK_WAIT_BEFORE_CLOSE_S = 60.0
SHARED_MEMORY = False  # see the module docstring (Bytes): under CPU starvation it lost messages

log = logging.getLogger(__name__)

_ENDPOINT_RE = re.compile(r"tcp/(?P<host>[^:/]+):(?P<port>\d{1,5})")

_opened_in_pid: int | None = None
_forked_after_open = False


def _after_fork_in_child() -> None:
    global _forked_after_open
    if _opened_in_pid is not None:
        _forked_after_open = True


os.register_at_fork(after_in_child=_after_fork_in_child)


# ----------------------------------------------------------------------------------------------------------
# Key expressions.


# ----------------------------------------------------------------------------------------------------------
# Sessions.


def endpoint(port: int, host: str = LOOPBACK) -> str:
    """``tcp/<host>:<port>``; port 0 lets the OS choose when listening."""
    return f"tcp/{host}:{int(port)}"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for tests; another process may take it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((LOOPBACK, 0))
        return int(probe.getsockname()[1])


def is_loopback(e: str) -> bool:
    match = _ENDPOINT_RE.fullmatch(e)
    return match is not None and match["host"] == LOOPBACK


def _check_endpoints(what: str, endpoints: list[str], allow_remote: bool) -> list[str]:
    if isinstance(endpoints, str) or not all(isinstance(e, str) for e in endpoints):
        raise ValueError(f"{what}: expected a list of endpoint strings, got {endpoints!r}")
    for e in endpoints:
        match = _ENDPOINT_RE.fullmatch(e)
        if match is None and not allow_remote:
            raise ValueError(f"{what}: expected tcp/<host>:<port>, got {e!r}")
        if match is not None and not allow_remote and match["host"] != LOOPBACK:
            raise ValueError(f"{what}: {e!r} is not on {LOOPBACK} (pass allow_remote=True to allow it)")
    return list(endpoints)


def read_auth_file(path: str | os.PathLike) -> tuple[str, str]:
    """Check an auth file (``user:password`` lines, zenoh's usrpwd dictionary) and return its first entry,
    the credentials this process presents. ``ValueError`` names the file and line; it never shows a
    password."""
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"auth file {path}: cannot read it ({type(err).__name__}: {err})") from None
    entries = []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        user, colon, password = line.partition(":")
        if not colon or not user.strip() or not password.strip():
            raise ValueError(f"auth file {path}, line {number}: expected user:password with neither empty")
        entries.append((user.strip(), password.strip()))
    if not entries:
        raise ValueError(f"auth file {path}: no user:password line")
    if os.stat(path).st_mode & 0o077:
        log.warning("auth file %s can be read by other users: chmod 600 it", path)
    return entries[0]


def session_config(
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    *,
    allow_remote: bool = False,
    auth_file: str | os.PathLike | None = None,
    insecure: bool = False,
) -> zenoh.Config:
    """The zenoh configuration ``open_session`` uses (see the module docstring for the choices).

    ``auth_file`` turns on user/password authentication (on any endpoint); an endpoint off 127.0.0.1 needs
    it, or ``insecure=True``."""
    listen = _check_endpoints("listen", [endpoint(DEFAULT_PORT)] if listen is None else listen, allow_remote)
    connect = _check_endpoints("connect", connect or [], allow_remote)
    remote = [(what, e) for what, some in (("listen", listen), ("connect", connect)) for e in some
              if not is_loopback(e)]
    if remote and auth_file is None and not insecure:
        what, e = remote[0]
        raise ValueError(f"{what}: {e!r} is not on {LOOPBACK}, and endpoints other than {LOOPBACK} need Zenoh "
                         "authentication: give an auth file of user:password lines (--auth-file PATH, "
                         "auth_file=) or run without it on a trusted network with --insecure (insecure=True)")
    if remote and auth_file is None:
        log.warning("%s %s: no authentication (--insecure): anyone who can reach it can join the run", *remote[0])
    config = zenoh.Config()
    settings = {
        "mode": "peer",
        "listen/endpoints": listen,
        "connect/endpoints": connect,
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": True,
        "scouting/gossip/multihop": False,
        # zenoh refuses bigger messages itself, before they reach wire.decode
        "transport/link/rx/max_message_size": codec.MAX_MESSAGE_BYTES + 4096,
        "transport/shared_memory/enabled": SHARED_MEMORY,
        # a BLOCK put waiting longer than this closes the link (zenoh's default: 5 s), see the docstring
        "transport/link/tx/queue/congestion_control/block/wait_before_close": int(BLOCK_WAIT_BEFORE_CLOSE_S * 1e6),
    }
    if auth_file is not None:
        user, password = read_auth_file(auth_file)
        settings.update({"transport/auth/usrpwd/user": user, "transport/auth/usrpwd/password": password,
                         "transport/auth/usrpwd/dictionary_file": str(Path(auth_file).resolve())})
    for key, value in settings.items():
        config.insert_json5(key, json.dumps(value))
    return config


def open_session(
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    *,
    allow_remote: bool = False,
    auth_file: str | os.PathLike | None = None,
    insecure: bool = False,
) -> zenoh.Session:
    """Open a peer session listening on ``listen`` (default ``[endpoint(DEFAULT_PORT)]``) and connecting to
    ``connect`` (retried in the background until they are up). Close it with ``session.close()``.
    ``allow_remote``, ``auth_file`` and ``insecure``: see the module docstring (Security).

    Call it in the process that uses it, after start-up; raises ``RuntimeError`` in a forked child whose
    parent had opened a session (zenoh's threads do not survive a fork).
    """
    global _opened_in_pid
    if _forked_after_open:
        raise RuntimeError("open_session: this process was forked after a zenoh session was opened; "
                           "start it with subprocess or the 'spawn' context instead")
    session = zenoh.open(session_config(listen, connect, allow_remote=allow_remote, auth_file=auth_file,
                                        insecure=insecure))
    _opened_in_pid = os.getpid()
    return session


def undeclare(*entities: Any) -> None:
    """Undeclare each of ``entities`` (publishers, subscribers, queryables; ``None`` skipped), ignoring the
    errors of a session that is closing already."""
    for entity in entities:
        if entity is None:
            continue
        try:
            entity.undeclare()
        except Exception:  # noqa: BLE001 - the session may be closing already
            pass


CLOSE_LINGER_S = 0.3  # how long ``close_session`` lets zenoh's queues empty before it closes


def close_session(session: zenoh.Session, linger_s: float = CLOSE_LINGER_S) -> None:
    """Close ``session`` after ``linger_s`` seconds without puts of ours.

    A BLOCK put returns once its message is in zenoh's transmit queue, not on the wire. Zenoh 1.10 closes a
    link by cancelling its writer task and then writing what is still queued: a batch cut off mid-write
    breaks the stream's framing and what follows it can be lost, or arrive as garbage (one CI run of the
    flood test ended 2 messages short with 1 reject too many, every message numbered, none missing in
    between). Waiting a moment first lets the queue empty while the link works normally; the final
    counters of a role then match what its peers received. Use it wherever the last puts matter."""
    if linger_s > 0:
        time.sleep(linger_s)
    session.close()


def wait_for_peers(session: zenoh.Session, count: int = 1, timeout: float = 10.0) -> bool:
    """Wait until ``session`` is connected to at least ``count`` peers; returns whether it is."""
    deadline = time.monotonic() + timeout
    while len(session.info.peers_zid()) < count:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


# ----------------------------------------------------------------------------------------------------------
# Puts, subscriptions and queries.


def payload_bytes(payload: zenoh.ZBytes | None) -> bytes:
    """Python bytes of a sample's or query's payload (one copy; empty for None)."""
    return b"" if payload is None else payload.to_bytes()


def declare_data_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher that blocks rather than drops when the queue is full, with reliable delivery."""
    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
    )


def put(session: zenoh.Session, key: str, payload: bytes) -> None:
    """One blocking put (for occasional messages; declare a publisher for a stream)."""
    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def is_matched(entity: zenoh.Publisher | zenoh.Querier) -> bool:
    """Whether a subscriber (for a publisher) or a queryable (for a querier) matches ``entity``'s key."""
    return bool(entity.matching_status.matching)


def wait_matched(entity: zenoh.Publisher | zenoh.Querier, timeout: float = 10.0) -> bool:
    """Wait until ``is_matched(entity)``; returns whether it is. Declarations take a moment to reach the
    other peers, so a put or get right after start-up may find nobody yet."""
    deadline = time.monotonic() + timeout
    while not is_matched(entity):
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


def subscribe(
    session: zenoh.Session, key: str, on_payload: Callable[[str, bytes], None]
) -> zenoh.Subscriber:
    """Call ``on_payload(key, payload_bytes)`` for each sample on ``key`` (on a zenoh thread: keep it short,
    hand work to the process's own loop). An exception in it is logged, not raised."""

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            on_payload(str(sample.key_expr), payload_bytes(sample.payload))
        except Exception:
            log.exception("subscriber on %s: handler failed", key)

    return session.declare_subscriber(key, on_sample)


class Inbound:
    """The samples on a key, queued by zenoh in a FIFO of ``capacity`` for the process's own thread to
    ``take``: no Python callback runs on zenoh's threads, so the taking thread never waits for the GIL to
    come back from one (a shard's whole insert load, thousands of messages a second). A full FIFO
    holds zenoh's receiving thread for that link (backpressure to its senders, nothing dropped), so the
    process must take often, above all while it waits for something else."""

    def __init__(self, session: zenoh.Session, key: str, capacity: int) -> None:
        if not (isinstance(capacity, int) and capacity >= 1):
            raise ValueError(f"capacity: must be an integer >= 1, got {capacity!r}")
        self.key = key
        self._subscriber = session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))

    def take(self, most: int) -> list[bytes]:
        """Up to ``most`` payloads queued now, oldest first (never waits)."""
        taken: list[bytes] = []
        while len(taken) < most and (sample := self._subscriber.try_recv()) is not None:
            taken.append(payload_bytes(sample.payload))
        return taken

    def undeclare(self) -> None:
        self._subscriber.undeclare()


class QueryError(RuntimeError):
    """The queryable answered with an error reply; ``code`` is the responder's refusal code
    (``wire.REFUSALS``) when it refused, else None (it failed)."""

    def __init__(self, message: str, code: str | None = None) -> None:
        super().__init__(message)
        self.code = code


class Refusal(RuntimeError):  # noqa: N818 - a refusal is an answer, not an error of this process
    """Raised by a responder to answer "not now" or "not this" with a typed ``code`` (``wire.REFUSALS``) and
    a detail: an error reply ``refused <code>: <detail>``, no log line."""

    def __init__(self, code: str, detail: str = "") -> None:
        if code not in wire.REFUSALS:
            raise ValueError(f"code: must be one of {wire.REFUSALS}, got {code!r}")
        super().__init__(f"{code}: {detail}" if detail else code)
        self.code = code
        self.detail = detail


_REFUSED = "refused "

def declare_responder(
    session: zenoh.Session, key: str, respond: Callable[[bytes], bytes]
) -> zenoh.Queryable:
    """A queryable on ``key`` answering each query's payload with ``respond(payload)``.

    ``respond`` runs on a zenoh thread; an exception in it becomes an error reply (``QueryError`` at the
    querier) and a log line. For slow answers, declare the queryable with a channel and ``recv`` instead.
    """

    def on_query(query: zenoh.Query) -> None:
        with query:  # finalises the query on exit, so the querier does not wait for its timeout
            try:
                answer = respond(payload_bytes(query.payload))
            except Refusal as err:
                query.reply_err(f"{_REFUSED}{err}"[:200])
                return
            except Exception as err:  # noqa: BLE001 - a responder's bug answers an error, the process serves on
                log.warning("queryable %s: %s: %s", key, type(err).__name__, err)
                query.reply_err(f"{type(err).__name__}: {err}"[:200])
                return
            query.reply(key, answer)  # our keys are concrete; a query's may hold wildcards

    return session.declare_queryable(key, on_query)


def query_one(
    session: zenoh.Session, key: str, payload: bytes | None = None, timeout: float = QUERY_TIMEOUT_S
) -> bytes:
    """Send a query to ``key`` and return the first reply's payload.

    Raises ``TimeoutError`` when no reply comes within ``timeout`` seconds (or nothing answers ``key``)
    and ``QueryError`` for an error reply.
    """
    started = time.monotonic()
    replies = session.get(
        key,
        payload=payload,
        timeout=timeout,
        congestion_control=zenoh.CongestionControl.BLOCK,
        consolidation=zenoh.ConsolidationMode.NONE,  # deliver the first reply at once, do not wait for more
    )
    for reply in replies:
        if reply.ok is not None:
            return payload_bytes(reply.ok.payload)
        problem = payload_bytes(reply.err.payload if reply.err else None).decode(errors="replace")
        # zenoh's own "Timeout" error: usually without a replier id, but under load seen with one
        if reply.replier_id is None or problem.strip() == "Timeout":
            break
        code = None
        if problem.startswith(_REFUSED):
            code = problem[len(_REFUSED):].split(":", 1)[0].strip()
            code = code if code in wire.REFUSALS else None
        raise QueryError(f"{key}: {problem}", code)
    elapsed = time.monotonic() - started
    raise TimeoutError(f"{key}: no reply after {elapsed:.2f} s (timeout {timeout} s)")


def query_all(
    session: zenoh.Session, key: str, payload: bytes | None = None, timeout: float = QUERY_TIMEOUT_S
) -> list[tuple[str, bytes | QueryError]]:
    """Send a query to ``key`` (wildcards allowed) and collect every reply within ``timeout`` seconds:
    ``(the replier's key, its payload)`` or ``(key, QueryError)`` for an error reply."""
    out: list[tuple[str, bytes | QueryError]] = []
    replies = session.get(key, payload=payload, timeout=timeout, congestion_control=zenoh.CongestionControl.BLOCK,
                          consolidation=zenoh.ConsolidationMode.NONE)
    for reply in replies:
        if reply.ok is not None:
            out.append((str(reply.ok.key_expr), payload_bytes(reply.ok.payload)))
        elif reply.replier_id is not None:
            problem = payload_bytes(reply.err.payload if reply.err else None).decode(errors="replace")
            if problem.strip() != "Timeout":
                out.append((key, QueryError(f"{key}: {problem}")))
    return out


# ----------------------------------------------------------------------------------------------------------
# Liveliness.


def declare_alive(session: zenoh.Session, run: str, role: str, id: int) -> zenoh.LivelinessToken:
    """A liveliness token at ``keys.alive(run, role, id)``; it disappears when undeclared, when the session
    closes, or when the process dies (after zenoh's lease, 10 s by default)."""
    return session.liveliness().declare_token(keys.alive(run, role, id))


def list_alive(session: zenoh.Session, run: str, timeout: float = 1.0) -> set[tuple[str, int]]:
    """``(role, id)`` of every process of ``run`` whose liveliness token is up (this session's included)."""
    found: set[tuple[str, int]] = set()
    for reply in session.liveliness().get(keys.alive_all(run), timeout=timeout):
        if reply.ok is not None:
            try:
                found.add(keys.role_and_id(str(reply.ok.key_expr)))
            except ValueError:
                log.warning("list_alive: ignoring token %s", reply.ok.key_expr)
    return found


def watch_alive(
    session: zenoh.Session, run: str, on_change: Callable[[str, int, bool], None]
) -> zenoh.Subscriber:
    """Call ``on_change(role, id, alive)`` when a process of ``run`` comes up (True) or goes (False),
    starting with those already up."""

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            role, id = keys.role_and_id(str(sample.key_expr))
            on_change(role, id, sample.kind == zenoh.SampleKind.PUT)
        except Exception:
            log.exception("watch_alive: handler failed for %s", sample.key_expr)

    return session.liveliness().declare_subscriber(keys.alive_all(run), on_sample, history=True)
