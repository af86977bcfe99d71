"""The bus: a Zenoh session bound to one rig, with typed publishers, subscribers and queries.

Everything a service puts or reads goes through here, named by the topic registry, so QoS,
encodings and key layout come from one place. Payloads that fail validation are counted per
key, logged (rate-limited) and dropped; a subscriber never raises into Zenoh's threads.

Sessions are opened loopback-only with multicast scouting off: nothing on the lab network
joins by accident. A rig that leaves loopback runs mutual TLS with one certificate per
identity and an ACL on the router (``common/security.py``). Use the bus as a context manager
so the session is closed on every exit path (a Zenoh session with live callbacks otherwise
keeps the process from exiting).
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, Literal, TypeVar, cast

import zenoh

from drivesim.common.clock import Clock, SystemClock
from drivesim.common.config import RigConfig, ZenohSection
from drivesim.common.messages import DecodeError, Message, decode, encode, wire_encoding
from drivesim.common.security import OPERATOR, tls_config
from drivesim.common.topics import Congestion, Kind, Topic, rig_prefix, topic

log = logging.getLogger("drivesim.bus")

M = TypeVar("M", bound=Message)
Role = Literal["router", "peer", "client"]

_PRIORITY = {
    "REAL_TIME": zenoh.Priority.REAL_TIME,
    "INTERACTIVE_HIGH": zenoh.Priority.INTERACTIVE_HIGH,
    "INTERACTIVE_LOW": zenoh.Priority.INTERACTIVE_LOW,
    "DATA_HIGH": zenoh.Priority.DATA_HIGH,
    "DATA": zenoh.Priority.DATA,
    "DATA_LOW": zenoh.Priority.DATA_LOW,
    "BACKGROUND": zenoh.Priority.BACKGROUND,
}
_CONGESTION = {Congestion.DROP: zenoh.CongestionControl.DROP, Congestion.BLOCK: zenoh.CongestionControl.BLOCK}


def publisher_qos(t: Topic) -> dict[str, Any]:
    """Zenoh publisher options for a topic's QoS (benchmarks' raw publishers use them too)."""
    return {
        "congestion_control": _CONGESTION[t.qos.congestion],
        "priority": _PRIORITY[t.qos.priority.value],
        "express": t.qos.express,
    }


def zenoh_config(
    z: ZenohSection,
    role: Role,
    listen: list[str] | None = None,
    identity: str = OPERATOR,
    acl: dict[str, Any] | None = None,
) -> zenoh.Config:
    """Build a Zenoh config for one process of the rig.

    - router: listens on the rig's router endpoint;
    - peer: connects to the router and listens on loopback, so peers on one host link directly;
    - client: one link to the router (the embedded box, or any remote tool).

    With ``[zenoh] certs`` the link is mutual TLS as ``identity`` (the certificate's CN), peers
    join as clients (every sample then passes the router, which enforces ``acl``).
    """
    if z.secure and role == "peer":
        role = "client"
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(role))
    conf.insert_json5("scouting/multicast/enabled", "false")
    # Stamp every sample at its source: the recorder's publish times and HLC order come from it.
    conf.insert_json5("timestamping/enabled", json.dumps({"router": True, "peer": True, "client": True}))
    conf.insert_json5("transport/link/tx/lease", str(int(z.lease_ms)))
    if role == "router":
        conf.insert_json5("listen/endpoints", json.dumps(listen if listen is not None else [z.router]))
    else:
        conf.insert_json5("connect/endpoints", json.dumps([z.router]))
        # Keep retrying the router in the background instead of failing at open.
        conf.insert_json5("connect/timeout_ms", "-1" if role == "peer" else "5000")
        peer_listen = listen if listen is not None else (z.listen if role == "peer" else [])
        conf.insert_json5("listen/endpoints", json.dumps(peer_listen))
    if z.secure:
        conf.insert_json5("transport/link/tls", json.dumps(tls_config(z.certs, role, identity)))
        if role == "router":
            if acl is None:
                raise ValueError("a secured router needs its access-control list")
            conf.insert_json5("access_control", json.dumps(acl))
    for path, value in z.json5.items():
        conf.insert_json5(path, json.dumps(value))
    return conf


class Counters:
    """Thread-safe named counters (decode errors, drops, ...), reported in status."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: collections.Counter[str] = collections.Counter()

    MAX = 2**63 - 1  # a count saturates here: status must always encode, whatever a sender claimed

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counts[name] = min(self.MAX, self._counts[name] + max(0, n))

    def get(self, name: str) -> int:
        with self._lock:
            return self._counts[name]

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)


class RateMeter:
    """Arrival rate over the last couple of seconds."""

    def __init__(self, window: int = 256) -> None:
        self._times: collections.deque[int] = collections.deque(maxlen=window)

    def mark(self, now_ns: int) -> None:
        self._times.append(now_ns)

    def rate_hz(self, now_ns: int, window_ns: int = 2_000_000_000) -> float:
        times = list(self._times)
        recent = [t for t in times if now_ns - t < window_ns]
        if len(recent) < 2 or recent[-1] == recent[0]:
            return 0.0
        return (len(recent) - 1) * 1e9 / (recent[-1] - recent[0])


class Waker:
    """A condition a service loop sleeps on; every subscriber that matters pokes it."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._version = 0

    def poke(self) -> None:
        with self._cond:
            self._version += 1
            self._cond.notify_all()

    @property
    def version(self) -> int:
        return self._version

    def wait(self, seen: int, timeout_s: float | None) -> int:
        """Wait until something new arrived after version ``seen`` or the timeout passed."""
        with self._cond:
            if self._version == seen:
                self._cond.wait(timeout_s)
            return self._version


@dataclass
class Received(Generic[M]):
    msg: M
    key: str
    recv_ns: int  # monotonic time of arrival
    publish_ns: int  # Zenoh timestamp (ns since epoch) or 0


class LogLimiter:
    """Log the first few problems per key, then every hundredth."""

    def __init__(self) -> None:
        self._seen: collections.Counter[str] = collections.Counter()

    def should_log(self, key: str) -> bool:
        self._seen[key] += 1
        n = self._seen[key]
        return n <= 5 or n % 100 == 0


class Subscriber(Generic[M]):
    """A typed subscriber. ``latest`` mode keeps only the newest message (state, setpoints);
    ``queue`` mode keeps every message in order (events, commands) up to ``maxlen``.

    ``pull``: samples wait in a Zenoh ring buffer (in Rust) and are decoded only when taken, so
    nothing in this process's Python runs per arriving message — for inputs that arrive far
    faster than they are read (a 30 Hz view of 1000 Hz state). The cost: ``recv_ns`` is the
    time of the take, ``received`` and the rate count what was taken, a bad payload that a newer
    one replaced before the take is never seen, and a queue past ``maxlen`` loses its oldest
    uncounted. Needs ``on_message`` and ``waker`` unset (nothing runs on arrival).

    ``stamp_arrival`` (with ``pull``): one line of Python runs per arrival, on Zenoh's callback
    thread, and only stamps it (the monotonic clock) and keeps the undecoded sample; the decode
    still waits for the take. ``recv_ns`` is then the arrival, not the take: for a consumer whose
    timing follows the arrivals (the platform's write grid) but who takes them later.
    """

    def __init__(
        self,
        bus: Bus,
        topic_: Topic,
        key_expr: str,
        mode: Literal["latest", "queue"],
        waker: Waker | None,
        maxlen: int,
        on_message: Callable[[Received[M]], None] | None,
        pull: bool = False,
        stamp_arrival: bool = False,
    ) -> None:
        if topic_.msg_type is None:
            raise ValueError(f"topic {topic_.name} carries no messages")
        if pull and (on_message is not None or waker is not None):
            raise ValueError("a pull subscriber runs nothing on arrival: no on_message, no waker")
        if stamp_arrival and not pull:
            raise ValueError("stamp_arrival is for a pull subscriber (a pushed sample is stamped as it comes)")
        self.topic = topic_
        # Topic is not generic: the caller names the type of the topic it subscribes to.
        self.type = cast("type[M]", topic_.msg_type)
        self.key_expr = key_expr
        self.mode = mode
        self._bus = bus
        self._waker = waker
        self._on_message = on_message
        self._lock = threading.Lock()
        self._latest: Received[M] | None = None
        self._queue: collections.deque[Received[M]] = collections.deque(maxlen=maxlen)
        self.received = 0
        self.rejected = 0
        self.overflowed = 0
        self.last_error = ""
        self.rate = RateMeter()
        self._own = threading.Event()  # set when a message arrived since the last take
        self.pull = pull
        self._z: Any
        # Arrivals stamped and kept undecoded (stamp_arrival): a bounded deque, the oldest go first.
        self._stamped: collections.deque[tuple[int, zenoh.Sample]] | None = None
        if stamp_arrival:
            stamped: collections.deque[tuple[int, zenoh.Sample]] = collections.deque(
                maxlen=1 if mode == "latest" else maxlen
            )
            self._stamped = stamped
            monotonic_ns = time.monotonic_ns

            def stash(sample: zenoh.Sample) -> None:
                stamped.append((monotonic_ns(), sample))  # atomic under the interpreter lock

            self._z = bus.session.declare_subscriber(key_expr, stash)
        elif pull:
            ring: zenoh.handlers.RingChannel[zenoh.Sample] = zenoh.handlers.RingChannel(
                1 if mode == "latest" else maxlen
            )
            self._z = bus.session.declare_subscriber(key_expr, ring)
        else:
            self._z = bus.session.declare_subscriber(key_expr, self._on_sample)

    def _receive(self, sample: zenoh.Sample, recv_ns: int | None = None) -> Received[M] | None:
        """Decode one sample (arrived at ``recv_ns``, else now); a bad payload is counted and
        logged, never raised."""
        key = str(sample.key_expr)
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                return None
            msg = decode(self.type, sample.payload.to_bytes(), key)
        except DecodeError as exc:
            self.rejected += 1
            self.last_error = str(exc)
            self._bus.note_bad_payload(key, exc)
            return None
        except Exception as exc:  # a bug in decoding must not kill the subscription
            self.rejected += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            self._bus.note_bad_payload(key, exc)
            return None
        ts = sample.timestamp
        publish_ns = ts.get_time_as_ntp64().as_nanos() if ts is not None else 0
        return Received(msg, key, time.monotonic_ns() if recv_ns is None else recv_ns, publish_ns)

    def _pull(self) -> None:
        """Take what waits in the ring (a pull subscriber) into the latest slot or the queue."""
        stamped = self._stamped
        if stamped is not None:
            # What waits now, not what keeps coming while it is decoded: a flood cannot hold the
            # take (the deque's bound caps this at maxlen).
            for _ in range(len(stamped)):
                recv_ns, sample = stamped.popleft()
                self._store(self._receive(sample, recv_ns))
            return
        while True:
            try:
                sample = self._z.try_recv()
            except Exception:  # the subscription or session is closed
                return
            if sample is None:
                return
            self._store(self._receive(sample))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Runs on a Zenoh callback thread: never raise, never block.
        item = self._receive(sample)
        if item is None:
            return
        self._store(item)
        self._own.set()
        if self._on_message is not None:
            try:
                self._on_message(item)
            except Exception:
                log.exception("on_message handler for %s failed", item.key)
        if self._waker is not None:
            self._waker.poke()

    def _store(self, item: Received[M] | None) -> None:
        if item is None:
            return
        now = item.recv_ns
        with self._lock:
            self.received += 1
            self.rate.mark(now)
            if self.mode == "latest":
                self._latest = item
            else:
                if len(self._queue) == self._queue.maxlen:
                    self.overflowed += 1
                self._queue.append(item)

    def latest(self) -> Received[M] | None:
        """The newest message (latest mode), without consuming it."""
        if self.pull:
            self._pull()
        with self._lock:
            return self._latest

    def take_latest(self) -> Received[M] | None:
        """The newest message if one arrived since the last take, else None."""
        if self.pull:
            self._pull()
        with self._lock:
            item, self._latest = self._latest, None
        self._own.clear()
        return item

    def drain(self) -> list[Received[M]]:
        """Every queued message, oldest first."""
        if self.pull:
            self._pull()
        with self._lock:
            items = list(self._queue)
            self._queue.clear()
        self._own.clear()
        return items

    def wait(self, timeout_s: float) -> bool:
        """Block until a message arrives (or one is waiting); False on timeout."""
        if not self.pull:
            return self._own.wait(timeout_s)
        deadline = time.monotonic() + timeout_s
        while True:  # nothing signals a pull subscriber's arrivals: look every millisecond
            self._pull()
            with self._lock:
                if self._latest is not None or self._queue:
                    return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.001)

    def wait_for(self, predicate: Callable[[M], bool], timeout_s: float) -> M | None:
        """Wait for a message satisfying ``predicate``; for tools and tests."""
        deadline = time.monotonic() + timeout_s
        while True:
            items = [self.take_latest()] if self.mode == "latest" else self.drain()
            for item in items:
                if item is not None and predicate(item.msg):
                    return item.msg
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            self.wait(min(remaining, 0.1))

    def close(self) -> None:
        with contextlib.suppress(Exception):  # the session may already be closed
            self._z.undeclare()


class Publisher(Generic[M]):
    """A typed publisher: fills in ``seq`` and ``stamp_ns``, encodes, puts with the topic's QoS."""

    def __init__(self, bus: Bus, topic_: Topic, key: str) -> None:
        if topic_.kind is not Kind.PUB or topic_.msg_type is None:
            raise ValueError(f"topic {topic_.name} is not a publish topic")
        self.topic = topic_
        self.key = key
        self.type = topic_.msg_type
        self._bus = bus
        self.seq = 0
        self.rate = RateMeter()
        self._z = bus.session.declare_publisher(
            key, encoding=zenoh.Encoding(wire_encoding(topic_.msg_type)), **publisher_qos(topic_)
        )

    def put(self, msg: M) -> M:
        self.send(self.stamp(msg))
        return msg

    def stamp(self, msg: M) -> M:
        """Number and stamp ``msg`` as published now (``put`` is ``stamp`` then ``send``)."""
        if not isinstance(msg, self.type):
            raise TypeError(f"{self.topic.name} carries {self.type.__name__}, not {type(msg).__name__}")
        msg.seq = self.seq
        msg.stamp_ns = self._bus.clock.wall_ns()
        self.seq += 1
        return msg

    def send(self, msg: M) -> None:
        """Encode and put a message already stamped; with BLOCK this may wait for the network."""
        self._z.put(encode(msg))
        self.rate.mark(self._bus.clock.now_ns())

    def matched(self) -> bool:
        """Whether a subscriber anywhere on the rig is known to this session for this key."""
        try:
            status: Any = self._z.matching_status
            return bool(status.matching)
        except Exception:  # closed
            return False

    def on_match(self, callback: Callable[[], None]) -> Any:
        """Call ``callback`` (on a Zenoh thread: never block there) whenever a subscriber for
        this key becomes known after none was; keep the returned listener to keep it listening."""

        def changed(status: Any) -> None:
            if status.matching:
                callback()

        return self._z.declare_matching_listener(changed)

    def put_raw(self, payload: bytes) -> None:
        """Put bytes as they are (replay, and tests that attack subscribers)."""
        self._z.put(payload)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._z.undeclare()


class BackgroundPublisher(Generic[M]):
    """A publisher whose puts happen on a thread of its own, so a blocking put (a recorded key
    on a congested or cut link) never holds the caller: the platform's watchdog loop publishes
    its state through one. Messages are numbered when handed over; if more than ``maxlen``
    wait, the oldest are dropped and counted, and show as sequence gaps in a recording."""

    def __init__(self, pub: Publisher[M], maxlen: int = 256) -> None:
        self.pub = pub
        self.topic = pub.topic
        self.rate = pub.rate
        self.dropped = 0
        self._queue: collections.deque[M] = collections.deque()
        self._maxlen = maxlen
        lock = threading.Lock()
        self._work = threading.Condition(lock)  # something to send, or closed
        self._idle = threading.Condition(lock)  # everything handed over was sent
        self._busy = False
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"publish-{pub.topic.name}", daemon=True)
        self._thread.start()

    @property
    def seq(self) -> int:
        return self.pub.seq

    def put(self, msg: M) -> M:
        self.pub.stamp(msg)
        with self._work:
            if len(self._queue) >= self._maxlen:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(msg)
            self._work.notify()
        return msg

    def _run(self) -> None:
        while True:
            with self._work:
                while not self._queue and not self._closed:
                    self._busy = False
                    self._idle.notify_all()
                    self._work.wait()
                if not self._queue:
                    return
                msg = self._queue.popleft()
                self._busy = True
            try:
                self.pub.send(msg)
            except Exception:  # a closed session at shutdown: nothing more to send
                log.debug("background put on %s failed", self.pub.key, exc_info=True)

    def flush(self, timeout_s: float) -> bool:
        """Wait until everything handed over was put (True) or the timeout passed."""
        deadline = time.monotonic() + timeout_s
        with self._idle:
            while self._queue or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._idle.wait(left)
        return True

    def close(self) -> None:
        with self._work:
            self._closed = True
            self._work.notify_all()
        self._thread.join(1.0)
        self.pub.close()


@dataclass
class QueryResult(Generic[M]):
    replies: list[tuple[str, M]] = field(default_factory=list)
    errors: list[tuple[str, str]] = field(default_factory=list)


class Bus:
    """A Zenoh session for one rig. Open with :meth:`open`; close with ``with`` or :meth:`close`."""

    def __init__(self, session: zenoh.Session, rig: str, clock: Clock | None = None) -> None:
        self.session = session
        self.rig = rig
        self.prefix = rig_prefix(rig)
        self.clock: Clock = clock or SystemClock()
        self.counters = Counters()
        self._limiter = LogLimiter()
        self._closeables: list[Any] = []
        self._tokens: list[Any] = []
        self._lock = threading.Lock()
        self.closed = False

    @classmethod
    def open(
        cls,
        cfg: RigConfig,
        role: Role = "peer",
        clock: Clock | None = None,
        listen: list[str] | None = None,
        identity: str = OPERATOR,
        acl: dict[str, Any] | None = None,
    ) -> Bus:
        """``identity``: the certificate a secured rig's session presents (a service's name;
        tools and people are ``operator``). ``acl``: the router's access-control list."""
        session = zenoh.open(zenoh_config(cfg.zenoh, role, listen, identity, acl))
        return cls(session, cfg.rig, clock)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            items, self._closeables = self._closeables, []
            self._tokens.clear()
        # Undeclare before closing: callback entities otherwise keep the process alive.
        for item in reversed(items):
            with contextlib.suppress(Exception):
                item.close() if hasattr(item, "close") else item.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()

    # ------------------------------------------------------------------ helpers

    def key(self, topic_name: str, **values: str) -> str:
        return topic(topic_name).key_for(self.rig, **values)

    def note_bad_payload(self, key: str, exc: Exception) -> None:
        self.counters.add("bad_payload")
        self.counters.add(f"bad_payload:{key[len(self.prefix) + 1 :]}")
        if self._limiter.should_log(key):
            log.warning("dropped a bad payload: %s", exc)

    def _track(self, obj: Any) -> Any:
        with self._lock:
            self._closeables.append(obj)
        return obj

    # ------------------------------------------------------------------ pub/sub

    def publisher(self, topic_name: str, **values: str) -> Publisher[Any]:
        t = topic(topic_name)
        return self._track(Publisher(self, t, t.key_for(self.rig, **values)))

    def background_publisher(self, topic_name: str, **values: str) -> BackgroundPublisher[Any]:
        """A publisher that puts from its own thread (see :class:`BackgroundPublisher`)."""
        t = topic(topic_name)
        return self._track(BackgroundPublisher(Publisher(self, t, t.key_for(self.rig, **values))))

    def subscriber(
        self,
        topic_name: str,
        mode: Literal["latest", "queue"] = "latest",
        *,
        waker: Waker | None = None,
        maxlen: int = 10_000,
        on_message: Callable[[Received[Any]], None] | None = None,
        pull: bool = False,
        stamp_arrival: bool = False,
        **values: str,
    ) -> Subscriber[Any]:
        """Subscribe to a topic; unset placeholders match every instance (``pull`` and
        ``stamp_arrival``: see :class:`Subscriber`)."""
        t = topic(topic_name)
        sub = Subscriber(self, t, t.pattern(self.rig, **values), mode, waker, maxlen, on_message, pull, stamp_arrival)
        return self._track(sub)

    def subscribe_raw(self, key_expr: str, callback: Callable[[zenoh.Sample], None]) -> Any:
        """An untyped subscription (the recorder keeps unknown keys too)."""
        return self._track(self.session.declare_subscriber(key_expr, callback))

    # ------------------------------------------------------------------ queries

    def queryable(
        self,
        topic_name: str,
        handler: Callable[[Message | None, str], Message],
        **values: str,
    ) -> Any:
        """Serve a query topic. ``handler(request, selector_parameters)`` returns the reply message;
        a bad request payload is answered with an error and counted, never raised."""
        t = topic(topic_name)
        if t.kind is not Kind.QUERY or t.msg_type is None:
            raise ValueError(f"topic {topic_name} is not a query topic")
        key = t.key_for(self.rig, **values)
        reply_encoding = zenoh.Encoding(wire_encoding(t.msg_type))

        def on_query(query: zenoh.Query) -> None:
            try:
                request: Message | None = None
                if t.request_type is not None and query.payload is not None:
                    request = decode(t.request_type, query.payload.to_bytes(), key)
                reply = handler(request, str(query.parameters))
                reply.stamp_ns = self.clock.wall_ns()
                query.reply(key, encode(reply), encoding=reply_encoding)
            except DecodeError as exc:
                self.note_bad_payload(key, exc)
                query.reply_err(str(exc))
            except Exception as exc:
                log.exception("query handler on %s failed", key)
                query.reply_err(f"{type(exc).__name__}: {exc}")
            finally:
                query.drop()  # the final 'no more replies' goes out only when the query is dropped

        return self._track(self.session.declare_queryable(key, on_query))

    def query(
        self,
        topic_name: str,
        request: Message | None = None,
        timeout_s: float = 2.0,
        parameters: str = "",
        **values: str,
    ) -> QueryResult[Any]:
        """Ask every matching queryable; unset placeholders ask every instance. ``parameters``:
        the selector's parameters (``status`` takes ``params`` for the parameters too)."""
        t = topic(topic_name)
        if t.kind is not Kind.QUERY or t.msg_type is None:
            raise ValueError(f"topic {topic_name} is not a query topic")
        selector = t.pattern(self.rig, **values) + (f"?{parameters}" if parameters else "")
        payload = encode(request) if request is not None else None
        result: QueryResult[Any] = QueryResult()
        for reply in self.session.get(selector, payload=payload, timeout=timeout_s):
            if reply.ok is not None:
                key = str(reply.ok.key_expr)
                try:
                    result.replies.append((key, decode(t.msg_type, reply.ok.payload.to_bytes(), key)))
                except DecodeError as exc:
                    result.errors.append((key, str(exc)))
            elif reply.err is not None:
                result.errors.append((selector, reply.err.payload.to_string()))
        return result

    # ------------------------------------------------------------------ liveliness

    def declare_alive(self, service: str, instance: str) -> Any:
        token = self.session.liveliness().declare_token(
            topic("alive").key_for(self.rig, service=service, instance=instance)
        )
        with self._lock:
            self._tokens.append(token)  # a dropped token is undeclared at once
        return self._track(token)

    def alive(self, timeout_s: float = 1.0) -> list[tuple[str, str]]:
        """(service, instance) of every live token on this rig."""
        t = topic("alive")
        found = []
        for reply in self.session.liveliness().get(t.pattern(self.rig), timeout=timeout_s):
            if reply.ok is not None:
                m = t.match(self.rig, str(reply.ok.key_expr))
                if m:
                    found.append((m["service"], m["instance"]))
        return sorted(set(found))

    def watch_alive(self, callback: Callable[[str, str, bool], None]) -> Any:
        """Call ``callback(service, instance, alive)`` as tokens appear and vanish."""
        t = topic("alive")

        def on_sample(sample: zenoh.Sample) -> None:
            m = t.match(self.rig, str(sample.key_expr))
            if m:
                callback(m["service"], m["instance"], sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(t.pattern(self.rig), on_sample, history=True)
        return self._track(sub)
