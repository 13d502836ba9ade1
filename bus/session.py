"""Zenoh sessions and the Zenoh -> asyncio bridge (docs/design.md §6, docs/zenoh.md).

Layers, bottom up:

* configuration: ``router_config`` (the world: router mode, listens), ``client_config``
  (agents, tools: client mode, connect), both with multicast and gossip scouting off and a
  short link lease (``lease_ms``, default 1000 ms) so that a frozen process is noticed
  within about a second; ``free_port`` / ``loopback_endpoint`` for the launcher, and
  ``unix_endpoint`` (a Unix-domain socket) for the agents it starts on its own host;
* ``open_session``: a context manager, so sessions are always closed (an unclosed session
  with callback subscribers hangs the interpreter at exit);
* publishers (:class:`Publisher`: ``put(msg)``, ``put_bytes(data)``) with the QoS of their
  traffic: ``command_publisher`` (congestion control BLOCK, priority REAL_TIME: commands,
  lockstep observations, lifecycle) and ``state_publisher`` (DROP, DATA_HIGH: real-time
  state streams);
* the bridge: ``subscribe`` (every sample, in order), ``subscribe_latest`` (latest value per
  key), ``watch_liveliness``. Their Zenoh-thread callbacks only copy the bytes into a deque
  (or dict) and schedule one wake-up with ``loop.call_soon_threadsafe``; the event loop
  reads them with ``await sub.recv()`` or ``async for``;
* without an event loop, for the per-tick paths where every hop counts: ``Mailbox`` (one
  FIFO that several ``subscribe_into`` / ``watch_liveliness_into`` feed from the Zenoh
  threads; the consuming thread blocks in ``Mailbox.get(timeout)``: the lockstep world
  waits for N commands and liveliness changes in one place) and ``subscribe_blocking``
  (no Python callback at all: samples wait in a Zenoh FIFO channel and a worker thread
  blocks in ``recv()`` with the GIL released: the lockstep agent's control thread). One
  thread hop per message instead of a callback, a self-pipe write, an event-loop wake-up
  and a task switch.

Order: a session's subscribers must be declared before its liveliness token, and a sender
sends only after it has seen the receiver's token (a put sent before the remote
subscription has propagated is lost).

zenoh stays inside this module: no zenoh type is handed out, and a Zenoh failure to open a
session or to put is raised as :class:`SessionError`.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import os
import queue
import re
import socket
import threading
import time
from collections.abc import Iterator, Sequence
from typing import Any, NamedTuple

import zenoh

from bus.schema import encode

__all__ = [
    "DEFAULT_LEASE_MS",
    "free_port",
    "unix_endpoint",
    "loopback_endpoint",
    "check_endpoint",
    "router_config",
    "client_config",
    "SessionError",
    "open_session",
    "Publisher",
    "command_publisher",
    "state_publisher",
    "Received",
    "LivelinessEvent",
    "SubscriptionClosed",
    "Subscription",
    "LatestSubscription",
    "subscribe",
    "subscribe_latest",
    "watch_liveliness",
    "Mailbox",
    "subscribe_into",
    "watch_liveliness_into",
    "BlockingSubscription",
    "subscribe_blocking",
    "declare_alive",
    "ConfigServer",
    "query_bytes",
]

DEFAULT_LEASE_MS = 1000
_ENDPOINT_RE = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/[^\s]+")


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that was free a moment ago (bind to port 0, read, close).

    Racy by nature: the launcher picks it and hands it to the world at once."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def loopback_endpoint(port: int) -> str:
    """``"tcp/127.0.0.1:PORT"``; ``port`` in 1..65535."""
    if type(port) is not int or not 0 < port < 65536:
        raise ValueError(f"port: expected int in 1 .. 65535, found {port!r}")
    return f"tcp/127.0.0.1:{port}"


UNIX_PATH_MAX = 107  # sun_path is 108 bytes on Linux (104 on the BSDs and macOS), NUL included


def unix_endpoint(path: str | os.PathLike) -> str:
    """``"unixsock-stream/PATH"``: a Unix-domain stream socket, for sessions on one host
    (the world's local agents). Cheaper per message than loopback TCP; ``ValueError``
    when ``path`` is too long for a socket address."""
    text = os.fspath(path)
    if not text or len(os.fsencode(text)) > UNIX_PATH_MAX - 4:
        raise ValueError(f"path: expected a socket path of 1 .. {UNIX_PATH_MAX - 4} bytes, found {text!r} "
                         f"({len(os.fsencode(text))} bytes)")
    return f"unixsock-stream/{text}"


def check_endpoint(endpoint: object) -> str:
    """Return ``endpoint`` if it looks like a Zenoh locator (``tcp/HOST:PORT``, ``udp/...``,
    ``tls/...``, ``quic/...``, ``ws/...``, ``unixsock-stream/...``), else ``ValueError``."""
    if not isinstance(endpoint, str) or _ENDPOINT_RE.fullmatch(endpoint) is None:
        raise ValueError(f"endpoint: expected PROTO/ADDRESS such as tcp/127.0.0.1:7447, "
                         f"found {endpoint!r}")
    return endpoint


def _endpoints(name: str, endpoints: Sequence[str]) -> list[str]:
    if isinstance(endpoints, str) or not endpoints:
        raise ValueError(f"{name}: expected a non-empty sequence of endpoints, found {endpoints!r}")
    return [check_endpoint(e) for e in endpoints]


def _base(mode: str, lease_ms: int, low_latency: bool) -> zenoh.Config:
    if type(lease_ms) is not int or lease_ms < 100:
        raise ValueError(f"lease_ms: expected int >= 100, found {lease_ms!r}")
    if type(low_latency) is not bool:
        raise ValueError(f"low_latency: expected a bool, found {low_latency!r}")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", f'"{mode}"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    cfg.insert_json5("scouting/delay", "0")  # else open() waits ~500 ms for scouting
    cfg.insert_json5("transport/link/tx/lease", str(lease_ms))
    if low_latency:
        # Zenoh's low-latency unicast transport: put() writes to the link in the calling
        # thread (no transmission pipeline, no hop to a TX thread). It needs QoS off, so
        # priorities and congestion control no longer apply on such links; a put blocks
        # while the link's socket is full. Used where both ends ask for it, else the
        # default transport (a tool with a default configuration still connects).
        cfg.insert_json5("transport/unicast/lowlatency", "true")
        cfg.insert_json5("transport/unicast/qos/enabled", "false")
    return cfg


def router_config(*, listen: Sequence[str], connect: Sequence[str] = (),
                  lease_ms: int = DEFAULT_LEASE_MS, low_latency: bool = False) -> zenoh.Config:
    """The world's session: router mode listening on ``listen`` (e.g.
    ``[loopback_endpoint(port)]`` or ``["tcp/0.0.0.0:7447"]`` for other hosts), optionally
    also connecting to other routers; scouting off; link lease ``lease_ms``;
    ``low_latency``: offer Zenoh's low-latency transport (see ``_base``)."""
    cfg = _base("router", lease_ms, low_latency)
    cfg.insert_json5("listen/endpoints", _json_list(_endpoints("listen", listen)))
    if connect:
        cfg.insert_json5("connect/endpoints", _json_list(_endpoints("connect", connect)))
    return cfg


def client_config(*, connect: Sequence[str], lease_ms: int = DEFAULT_LEASE_MS,
                  low_latency: bool = False) -> zenoh.Config:
    """An agent's (or a tool's) session: client mode connecting to ``connect`` (the world's
    endpoint, e.g. ``tcp/HOST:PORT``); scouting off; link lease ``lease_ms``;
    ``low_latency``: ask for Zenoh's low-latency transport (see ``_base``)."""
    cfg = _base("client", lease_ms, low_latency)
    cfg.insert_json5("connect/endpoints", _json_list(_endpoints("connect", connect)))
    return cfg


def _json_list(items: list[str]) -> str:
    return "[" + ", ".join('"' + i.replace("\\", "\\\\").replace('"', '\\"') + '"' for i in items) + "]"


class SessionError(RuntimeError):
    """Zenoh could not open a session (no router at the endpoint, an address in use) or
    could not send; the message carries Zenoh's reason."""


@contextlib.contextmanager
def open_session(config: zenoh.Config, *, retry_s: float = 0.0) -> Iterator[zenoh.Session]:
    """Open a Zenoh session and always close it (``with open_session(cfg) as s:``).

    A client whose router is not up yet fails at once (``SessionError``); ``retry_s`` > 0
    retries every 50 ms for that long first. Close sessions before the event loop closes;
    never ``fork`` while one is open."""
    deadline = time.monotonic() + retry_s
    while True:
        try:
            session = zenoh.open(config)
            break
        except zenoh.ZError as exc:
            if time.monotonic() >= deadline:
                raise SessionError(str(exc)) from None
            time.sleep(0.05)
    try:
        yield session
    finally:
        session.close()


# --- publishers -----------------------------------------------------------------------------


class Publisher:
    """A declared publisher on ``key``: ``put(msg)`` encodes with ``bus.schema`` and returns
    the payload size, ``put_bytes(data)`` sends bytes already encoded."""

    __slots__ = ("key", "_pub")

    def __init__(self, session: zenoh.Session, key: str, congestion, priority):
        self.key = key
        try:
            self._pub = session.declare_publisher(key, congestion_control=congestion, priority=priority)
        except zenoh.ZError as exc:
            raise SessionError(f"publisher on {key}: {exc}") from None

    def put(self, msg: Any) -> int:
        data = encode(msg)
        self.put_bytes(data)
        return len(data)

    def put_bytes(self, data: bytes) -> None:
        try:
            self._pub.put(data)
        except zenoh.ZError as exc:
            raise SessionError(f"put on {self.key}: {exc}") from None


def command_publisher(session: zenoh.Session, key: str) -> Publisher:
    """Reliable control traffic (commands, lockstep observations, lifecycle): congestion
    control BLOCK, priority REAL_TIME (one priority, so these keep their order)."""
    return Publisher(session, key, zenoh.CongestionControl.BLOCK, zenoh.Priority.REAL_TIME)


def state_publisher(session: zenoh.Session, key: str) -> Publisher:
    """A state stream where only the latest value matters (real-time observations):
    congestion control DROP, priority DATA_HIGH. Pair with ``subscribe_latest``."""
    return Publisher(session, key, zenoh.CongestionControl.DROP, zenoh.Priority.DATA_HIGH)


# --- the asyncio bridge -----------------------------------------------------------------------


class Received(NamedTuple):
    """One sample handed to the event loop: its key expression and payload bytes."""

    key: str
    payload: bytes


class LivelinessEvent(NamedTuple):
    """A liveliness token appeared (``alive``) or disappeared (not ``alive``)."""

    key: str
    alive: bool


class SubscriptionClosed(Exception):
    """``recv()`` on a closed subscription whose queue is empty."""


class _Declared:
    """A declared Zenoh entity on ``key_expr``; ``close()`` (or ``with``) undeclares it once
    (if its session is still open)."""

    def __init__(self, key_expr: str, zobj: Any = None):
        self.key_expr = key_expr
        self._zobj = zobj

    def close(self) -> None:
        zobj, self._zobj = self._zobj, None
        if zobj is not None:
            with contextlib.suppress(zenoh.ZError):
                zobj.undeclare()

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Bridge(_Declared):
    """Zenoh thread -> event loop hand-off: the callback stores, schedules at most one
    pending wake-up, and returns; the loop side awaits an ``asyncio.Event``."""

    def __init__(self, key_expr: str, loop: asyncio.AbstractEventLoop | None):
        super().__init__(key_expr)
        self._loop = loop or asyncio.get_running_loop()
        self._event = asyncio.Event()
        self._wake_pending = False
        self._closed = False

    # Zenoh thread
    def _schedule(self) -> None:
        if not self._wake_pending:
            self._wake_pending = True
            try:
                self._loop.call_soon_threadsafe(self._wake)
            except RuntimeError:  # the loop is closed: nobody is listening any more
                pass

    # event loop
    def _wake(self) -> None:
        self._wake_pending = False
        self._event.set()

    def _has_items(self) -> bool:
        raise NotImplementedError

    def _pop(self) -> Any:
        raise NotImplementedError

    async def recv(self) -> Any:
        """The next item; waits for one. Raises ``SubscriptionClosed`` once closed and
        drained."""
        while True:
            if self._has_items():
                return self._pop()
            if self._closed:
                raise SubscriptionClosed(self.key_expr)
            self._event.clear()
            await self._event.wait()

    def try_recv(self) -> Any | None:
        """The next item if one is queued, else ``None``."""
        return self._pop() if self._has_items() else None

    def __aiter__(self) -> "_Bridge":
        return self

    async def __anext__(self) -> Any:
        try:
            return await self.recv()
        except SubscriptionClosed:
            raise StopAsyncIteration from None

    def close(self) -> None:
        """Undeclare the Zenoh entity (if its session is still open); wake waiters."""
        self._closed = True
        super().close()
        self._event.set()


class Subscription(_Bridge):
    """Every sample on ``key_expr``, in arrival order, as ``Received``. ``maxlen`` bounds
    the queue (oldest dropped and counted in ``dropped``); ``None``: unbounded."""

    def __init__(self, key_expr: str, loop: asyncio.AbstractEventLoop | None = None,
                 maxlen: int | None = None):
        super().__init__(key_expr, loop)
        self._q: collections.deque = collections.deque(maxlen=maxlen)
        self._maxlen = maxlen
        self.dropped = 0

    def _on_sample(self, sample: zenoh.Sample) -> None:  # Zenoh thread: copy, schedule, return
        q = self._q
        if self._maxlen is not None and len(q) >= self._maxlen:
            self.dropped += 1
        q.append(Received(str(sample.key_expr), sample.payload.to_bytes()))
        self._schedule()

    def _has_items(self) -> bool:
        return bool(self._q)

    def _pop(self) -> Received:
        return self._q.popleft()

    def __len__(self) -> int:
        return len(self._q)


class LatestSubscription(_Bridge):
    """Latest value per key on ``key_expr`` (state streams). ``recv()`` returns the next key
    holding a value not yet received (keys in first-arrival order); values overwritten
    before being received are counted in ``overwritten``. ``latest(key)`` peeks."""

    def __init__(self, key_expr: str, loop: asyncio.AbstractEventLoop | None = None):
        super().__init__(key_expr, loop)
        self._lock = threading.Lock()
        self._pending: dict[str, bytes] = {}
        self._latest: dict[str, bytes] = {}
        self.overwritten = 0

    def _on_sample(self, sample: zenoh.Sample) -> None:  # Zenoh thread
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        with self._lock:
            if key in self._pending:
                self.overwritten += 1
            self._pending[key] = payload
            self._latest[key] = payload
        self._schedule()

    def _has_items(self) -> bool:
        return bool(self._pending)

    def _pop(self) -> Received:
        with self._lock:
            key = next(iter(self._pending))
            return Received(key, self._pending.pop(key))

    def latest(self, key: str) -> bytes | None:
        """The last payload seen on ``key`` (received or not), or ``None``."""
        with self._lock:
            return self._latest.get(key)


class _LivelinessWatch(Subscription):
    def _on_sample(self, sample: zenoh.Sample) -> None:  # Zenoh thread
        self._q.append(LivelinessEvent(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))
        self._schedule()


def subscribe(session: zenoh.Session, key_expr: str, *, maxlen: int | None = None,
              remote_only: bool = False,
              loop: asyncio.AbstractEventLoop | None = None) -> Subscription:
    """Subscribe to ``key_expr``; ``await sub.recv()`` -> ``Received(key, payload)``.

    ``remote_only`` ignores this session's own puts. Call from the event loop (or pass
    ``loop``). Close with ``sub.close()`` or ``with``."""
    sub = Subscription(key_expr, loop, maxlen)
    kw = {"allowed_origin": zenoh.Locality.REMOTE} if remote_only else {}
    sub._zobj = session.declare_subscriber(key_expr, sub._on_sample, **kw)
    return sub


def subscribe_latest(session: zenoh.Session, key_expr: str, *, remote_only: bool = False,
                     loop: asyncio.AbstractEventLoop | None = None) -> LatestSubscription:
    """Subscribe to ``key_expr`` keeping only the latest payload per key."""
    sub = LatestSubscription(key_expr, loop)
    kw = {"allowed_origin": zenoh.Locality.REMOTE} if remote_only else {}
    sub._zobj = session.declare_subscriber(key_expr, sub._on_sample, **kw)
    return sub


def watch_liveliness(session: zenoh.Session, key_expr: str, *, history: bool = True,
                     loop: asyncio.AbstractEventLoop | None = None) -> Subscription:
    """Liveliness tokens on ``key_expr`` (e.g. ``RunKeys(run).alive_all``) as
    ``LivelinessEvent(key, alive)``; ``history`` also reports tokens already alive."""
    sub = _LivelinessWatch(key_expr, loop)
    sub._zobj = session.liveliness().declare_subscriber(key_expr, sub._on_sample, history=history)
    return sub


# --- without an event loop -----------------------------------------------------------------


class Mailbox:
    """Zenoh threads -> one consuming thread, no event loop: a FIFO of ``Received`` and
    ``LivelinessEvent`` items fed by ``subscribe_into`` / ``watch_liveliness_into`` (any
    number of them), in arrival order.

    ``put`` and ``wake`` may be called from any thread and from signal handlers (the queue
    is a ``queue.SimpleQueue``, whose ``put`` is reentrant); ``get`` belongs to one thread."""

    _WAKE = object()

    def __init__(self) -> None:
        self._q: queue.SimpleQueue = queue.SimpleQueue()

    def put(self, item: Any) -> None:
        self._q.put(item)

    def wake(self) -> None:
        """Make a waiting ``get`` return now (with whatever is queued, maybe nothing)."""
        self._q.put(self._WAKE)

    def get(self, timeout: float | None = 0.0) -> list:
        """Every queued item, oldest first; waits up to ``timeout`` s for the first one
        (``None``: no limit; 0: never waits). An empty list on timeout or ``wake``."""
        q = self._q
        try:
            if timeout is not None and timeout <= 0:
                first = q.get_nowait()
            else:
                first = q.get(timeout=timeout)
        except queue.Empty:
            return []
        out = [] if first is self._WAKE else [first]
        while True:
            try:
                item = q.get_nowait()
            except queue.Empty:
                return out
            if item is not self._WAKE:
                out.append(item)

    def __len__(self) -> int:
        return self._q.qsize()


def subscribe_into(session: zenoh.Session, key_expr: str, mailbox: Mailbox, *,
                   remote_only: bool = False) -> _Declared:
    """Every sample on ``key_expr`` into ``mailbox`` as ``Received(key, payload)``; the
    Zenoh-thread callback copies the bytes and returns. ``remote_only`` ignores this
    session's own puts."""
    put = mailbox.put

    def on_sample(sample: zenoh.Sample) -> None:  # Zenoh thread
        put(Received(str(sample.key_expr), sample.payload.to_bytes()))

    kw = {"allowed_origin": zenoh.Locality.REMOTE} if remote_only else {}
    return _Declared(key_expr, session.declare_subscriber(key_expr, on_sample, **kw))


def watch_liveliness_into(session: zenoh.Session, key_expr: str, mailbox: Mailbox, *,
                          history: bool = True) -> _Declared:
    """Liveliness tokens on ``key_expr`` into ``mailbox`` as ``LivelinessEvent(key,
    alive)``; ``history`` also reports tokens already alive."""
    put = mailbox.put
    kind_put = zenoh.SampleKind.PUT

    def on_sample(sample: zenoh.Sample) -> None:  # Zenoh thread
        put(LivelinessEvent(str(sample.key_expr), sample.kind == kind_put))

    return _Declared(key_expr, session.liveliness().declare_subscriber(key_expr, on_sample, history=history))


class BlockingSubscription(_Declared):
    """Every sample on ``key_expr``, in arrival order, for one worker thread: ``recv()``
    blocks (GIL released) until the next ``Received`` and raises ``SubscriptionClosed``
    once the subscription (or its session) is closed. No Python runs on Zenoh's threads:
    samples wait in a Zenoh FIFO channel of ``capacity`` (when it is full, Zenoh's receive
    thread waits: size it above the messages in flight). ``close()`` may be called from
    another thread and wakes a blocked ``recv()``."""

    def __init__(self, session: zenoh.Session, key_expr: str, capacity: int = 1024):
        super().__init__(key_expr, session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(capacity)))
        self._handler = self._zobj.handler  # recv on the handler: undeclare stays possible

    def recv(self) -> Received:
        if self._zobj is None:
            raise SubscriptionClosed(self.key_expr)
        try:
            sample = self._handler.recv()
        except zenoh.ZError:  # "channel is empty and closed"
            raise SubscriptionClosed(self.key_expr) from None
        return Received(str(sample.key_expr), sample.payload.to_bytes())


def subscribe_blocking(session: zenoh.Session, key_expr: str, *, capacity: int = 1024) -> BlockingSubscription:
    """Subscribe to ``key_expr`` for a worker thread's blocking ``recv()`` (see
    ``BlockingSubscription``)."""
    if type(capacity) is not int or capacity < 1:
        raise ValueError(f"capacity: expected int >= 1, found {capacity!r}")
    return BlockingSubscription(session, key_expr, capacity)


@contextlib.contextmanager
def declare_alive(session: zenoh.Session, key: str) -> Iterator[None]:
    """Hold a liveliness token on ``key`` for the ``with`` block (declare it after the
    subscribers). It also disappears when the session closes or the process dies."""
    token = session.liveliness().declare_token(key)
    try:
        yield
    finally:
        with contextlib.suppress(zenoh.ZError):
            token.undeclare()


class ConfigServer(_Declared):
    """Answer Zenoh queries on ``key`` with ``payload`` (the world serves the encoded
    ``config`` message so a restarted agent can fetch it). Set ``.payload`` to update;
    ``close()`` (or ``with``) undeclares."""

    def __init__(self, session: zenoh.Session, key: str, payload: bytes):
        self.payload = payload
        super().__init__(key, session.declare_queryable(key, self._on_query))

    def _on_query(self, query: zenoh.Query) -> None:  # Zenoh thread
        query.reply(self.key_expr, self.payload)


def _query_blocking(session: zenoh.Session, key: str, timeout_s: float) -> bytes | None:
    for reply in session.get(key, timeout=timeout_s):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
    return None


async def query_bytes(session: zenoh.Session, key: str, *, timeout_s: float = 2.0) -> bytes | None:
    """The first reply's payload to a query on ``key`` (``None``: no reply within
    ``timeout_s``). The blocking get runs in a worker thread."""
    return await asyncio.to_thread(_query_blocking, session, key, timeout_s)


