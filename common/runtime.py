"""The service runtime: a pure core inside a thin shell.

A service's logic is a :class:`Core`: it says which topics it reads (:meth:`Core.inputs`) and
writes, and :meth:`Core.step` turns an :class:`Inbox` and a time into messages to publish. It
never touches Zenoh or the system clock, so tests, benchmarks and lockstep replay call
``step()`` directly with a :class:`~drivesim.common.clock.ManualClock`.

The :class:`ServiceShell` runs a core on the bus: it delivers subscriptions into the inbox,
wakes the core at its deadlines or when a trigger input arrives, publishes what ``step()``
returns, and serves the instance's liveliness token, ``status`` and ``control`` queryables
(``params.get`` / ``params.set`` plus the core's own operations, applied between steps so a
change lands at a frame boundary). Every accepted parameter change is published on the
recorded ``params`` key.

A core that commands other services returns :class:`Call` s from :meth:`Core.take_calls`; the
shell makes those control queries on a worker thread, in order, and delivers each
:class:`CallResult` in the inbox of a later step (:meth:`Inbox.call_results`), so a slow or absent
service never blocks ``step()``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

from drivesim.common.bus import (
    BackgroundPublisher,
    Bus,
    Counters,
    LogLimiter,
    Publisher,
    RateMeter,
    Received,
    Subscriber,
    Waker,
)
from drivesim.common.clock import Clock, ManualClock, use_realtime_priority
from drivesim.common.config import ConfigError, Params
from drivesim.common.messages import (
    ControlReply,
    ControlRequest,
    Lifecycle,
    Message,
    ParamChange,
    Status,
    build_schema_hash,
)
from drivesim.common.topics import Topic, check_name, rate_off, rate_window_ns, topic
from drivesim.common.version import VERSION

log = logging.getLogger("drivesim.runtime")


class ControlError(Exception):
    """A control operation refused, with the reason the caller sees."""


@dataclass(frozen=True)
class Input:
    """One subscription of a core.

    ``latest``: only the newest message matters (state, setpoints); ``queue``: every message, in
    order (events, answers). ``trigger``: its arrival wakes the core at once (otherwise the core
    runs on its own deadlines and reads the newest value when it does). ``pull``: nothing in
    this process runs when a message arrives; what waits is fetched and decoded when the core
    looks at the input (``inbox.fresh``/``latest``/``queued``), so an input the core reads
    rarely, or after its outputs, costs nothing on arrival (see ``bus.Subscriber``).
    ``stamp_arrival`` (pull only): each arrival is stamped as it comes (still decoded at the
    take), so ``recv_ns`` is the arrival, not the take.
    """

    topic: str
    mode: Literal["latest", "queue"] = "latest"
    trigger: bool = False
    values: dict[str, str] = field(default_factory=dict)
    pull: bool = False
    stamp_arrival: bool = False
    maxlen: int = 10_000  # a queue's bound (the oldest go first)

    def __post_init__(self) -> None:
        if self.pull and self.trigger:
            raise ValueError(f"input {self.topic}: a pull input cannot trigger (nothing runs on arrival)")
        if self.stamp_arrival and not self.pull:
            raise ValueError(f"input {self.topic}: stamp_arrival is for a pull input")


@dataclass(frozen=True)
class Output:
    """One publication of a core. ``own_thread``: put from a thread of its own, so a blocking
    put on a congested or cut link never holds the step (the platform's state: its loop runs
    the watchdog)."""

    topic: str
    values: dict[str, str] = field(default_factory=dict)
    own_thread: bool = False


@dataclass(frozen=True)
class Call:
    """A control query a core asks its shell to make (``control/<service>/<instance>``)."""

    service: str
    op: str
    args: dict[str, Any] = field(default_factory=dict)
    instance: str = "main"
    tag: str = ""  # the core's own label, handed back with the result
    timeout_s: float = 2.0


@dataclass(frozen=True)
class CallResult:
    call: Call
    ok: bool  # the service answered and applied the operation
    answered: bool  # False: nothing answered within the timeout (the service is absent or hung)
    error: str = ""
    result: dict[str, Any] = field(default_factory=dict)


class Inbox:
    """What a core sees of its inputs at one step.

    A pull input (:meth:`attach_pull`) is taken from its subscriber when the core asks for it,
    not before the step: "fresh" then means "arrived since the core last looked".
    """

    def __init__(self) -> None:
        self._latest: dict[str, Received[Any]] = {}
        self._fresh: dict[str, Received[Any]] = {}
        self._queued: dict[str, list[Received[Any]]] = {}
        self._call_results: list[CallResult] = []
        self._pull: dict[str, Subscriber[Any]] = {}

    def attach_pull(self, name: str, sub: Subscriber[Any]) -> None:
        """Take ``name`` from ``sub`` on access (the shell does this for ``Input(pull=True)``)."""
        self._pull[name] = sub

    def _take(self, name: str) -> None:
        sub = self._pull.get(name)
        if sub is None:
            return
        if sub.mode == "latest":
            item = sub.take_latest()
            if item is not None:
                self.put_latest(name, item)
        else:
            self.put_queued(name, sub.drain())

    # Filled by the shell (or a test / replay) before each step.
    def put_latest(self, name: str, item: Received[Any]) -> None:
        self._latest[name] = item
        self._fresh[name] = item

    def put_queued(self, name: str, items: list[Received[Any]]) -> None:
        self._queued.setdefault(name, []).extend(items)
        if items:
            self._latest[name] = items[-1]

    def fresh(self, name: str) -> Received[Any] | None:
        """The newest message if it arrived since the previous step."""
        self._take(name)
        return self._fresh.get(name)

    def latest(self, name: str) -> Received[Any] | None:
        """The newest message ever received on that input (None before the first)."""
        self._take(name)
        return self._latest.get(name)

    def queued(self, name: str) -> list[Received[Any]]:
        self._take(name)
        return self._queued.get(name, [])

    def put_call_results(self, results: list[CallResult]) -> None:
        self._call_results.extend(results)

    def call_results(self) -> list[CallResult]:
        """Results of the core's calls that came back since the previous step, in call order."""
        return self._call_results

    def clear_step(self) -> None:
        """Forget what was fresh or queued; called by the shell after each step."""
        self._fresh.clear()
        self._queued.clear()
        self._call_results = []


class Core:
    """Base of every service's logic. Subclasses set ``service`` and ``params_type``."""

    service: ClassVar[str] = ""
    params_type: ClassVar[type[Params]] = Params
    watch_services: ClassVar[tuple[str, ...]] = ()  # liveliness of these reaches alive_changed()
    # SCHED_FIFO priority for a service on the frame path (0: normal scheduling); see
    # clock.use_realtime_priority. ``drivesim run --no-realtime`` leaves it at normal.
    realtime_priority: ClassVar[int] = 0

    def __init__(self, params: Params, instance: str = "main") -> None:
        self.params = params
        self.instance = instance
        self.clock: Clock | None = None  # injected by the shell (or a test); cores read time only through it
        self.counters = Counters()
        self.last_error = ""

    def inputs(self) -> dict[str, Input]:
        return {}

    def outputs(self) -> dict[str, Output]:
        return {}

    def attach(self, bus: Bus) -> None:
        """Called once with the shell's bus before any declaration. Only a core that must reach past
        typed inputs uses it (the recorder's raw subscription to the whole rig); others ignore it."""

    def start(self, now_ns: int) -> list[tuple[str, Message]]:
        """Called once in the shell's thread before the first step."""
        return []

    def next_wakeup_ns(self, now_ns: int) -> int | None:
        """When the core wants to run next without any trigger input (None: only on triggers)."""
        return None

    def step(self, now_ns: int, inbox: Inbox) -> list[tuple[str, Message]]:
        """Advance to ``now_ns`` and return (output name, message) pairs to publish."""
        return []

    def take_outputs(self) -> list[tuple[str, Message]]:
        """Messages produced by control operations, published right after them."""
        return []

    def alive_changed(self, service: str, instance: str, alive: bool, now_ns: int) -> None:
        """A watched service instance appeared or vanished (its liveliness token); before a step."""

    def take_calls(self) -> list[Call]:
        """Control queries to other services, asked for by start, step, control or stop. The shell
        makes them off the step thread; results arrive in a later step's inbox."""
        return []

    def check_params(self, values: dict[str, Any], now_ns: int) -> None:
        """Refuse (ControlError) a ``params.set`` whose values are well-typed but wrong for the
        core's state (e.g. following a cueing instance that does not exist); before anything
        is stored."""

    def params_changed(self, changed: dict[str, Any]) -> None:
        """Apply parameters already validated and stored in ``self.params``."""

    def control(self, op: str, args: dict[str, Any], now_ns: int) -> dict[str, Any]:
        """Service-specific control operations; raise :class:`ControlError` to refuse."""
        raise ControlError(f"unknown operation {op!r}")

    def stop(self, now_ns: int) -> list[tuple[str, Message]]:
        """Called once when the shell stops; last messages to publish."""
        return []

    def status_detail(self) -> dict[str, Any]:
        return {}


# ------------------------------------------------------------------ the shell


@dataclass
class _Pending:
    request: ControlRequest
    future: Future[ControlReply]


class ServiceShell:
    """Runs one core on the bus until :meth:`request_stop`."""

    STEP_ERRORS_BEFORE_EXIT = 50  # consecutive failures: the core is broken, let the launcher restart it

    def __init__(self, core: Core, bus: Bus, clock: Clock, realtime: bool = False) -> None:
        self.core = core
        self._realtime = realtime
        self.bus = bus
        self.clock = clock
        core.clock = clock
        self.service = check_name(core.service, "service")
        self.instance = check_name(core.instance, "instance")
        self.lifecycle = Lifecycle.STARTING
        self.started_ns = clock.now_ns()
        self.counters = Counters()
        self.last_error = ""
        self.waker = Waker()
        self.inbox = Inbox()
        self._stop = threading.Event()
        self._pending: list[_Pending] = []
        self._pending_lock = threading.Lock()
        self._subs: dict[str, Subscriber[Any]] = {}
        self._pubs: dict[str, Publisher[Any] | BackgroundPublisher[Any]] = {}
        self._pub_keys: dict[str, tuple[Topic, str]] = {}  # output name: its registry entry and relative key
        self._running_ns: int | None = None  # when the core started running (rates are judged after a window)
        self._background: dict[str, BackgroundPublisher[Any]] = {}
        self._has_triggers = False
        self._consecutive_errors = 0
        self._alive_events: list[tuple[str, str, bool]] = []
        self._step_lock = threading.RLock()  # the loop and trigger callbacks both step the core
        self._loop_wake_ns: int | None = None  # the deadline the loop sleeps until (None: not sleeping on one)
        self._exit_code = 0
        self._calls: queue.Queue[Call | None] = queue.Queue()
        self._calls_in_flight = 0
        self._call_results: list[CallResult] = []
        self._calls_lock = threading.Lock()
        self._call_worker: threading.Thread | None = None
        self._publish_log = LogLimiter()
        # Plain ints, written by the loop (or the trigger's thread) only: read by status to price
        # a step (tests/bench/bench_cpu.py) and to see a loop that wakes for nothing.
        self._loop_wakeups = 0
        self._loop_steps = 0
        self._trigger_steps = 0

    # -- setup ---------------------------------------------------------

    def _declare(self) -> None:
        self.core.attach(self.bus)
        for name, spec in self.core.inputs().items():
            # A trigger steps the core right in the subscriber's thread: one thread hand-off
            # less on the frame path than waking the loop (the loop keeps deadlines and controls).
            self._subs[name] = self.bus.subscriber(
                spec.topic,
                spec.mode,
                on_message=self._on_trigger if spec.trigger else None,
                pull=spec.pull,
                stamp_arrival=spec.stamp_arrival,
                maxlen=spec.maxlen,
                waker=None,  # given, so the type checker matches **spec.values to placeholders alone
                **spec.values,
            )
            self._has_triggers |= spec.trigger
            if spec.pull:
                self.inbox.attach_pull(name, self._subs[name])
        for name, out in self.core.outputs().items():
            if out.own_thread:
                self._pubs[name] = self._background[name] = self.bus.background_publisher(out.topic, **out.values)
            else:
                self._pubs[name] = self.bus.publisher(out.topic, **out.values)
            t = topic(out.topic)
            self._pub_keys[name] = (t, t.key.format(**out.values))
        # Parameter changes are put from the loop (a params.set, the starting ones said again),
        # and the key is BLOCK: through a thread of its own, so a congested or cut link never
        # holds the loop (the platform's runs the watchdog).
        self._params_pub = self.bus.background_publisher("params", service=self.service, instance=self.instance)
        # Set when the starting parameters went out before anyone had subscribed to them, and a
        # subscriber (the recorder) has since come: they are said once more, from the loop.
        self._params_heard_late = threading.Event()
        self._params_listener: Any = None
        self.bus.queryable("status", self._on_status, service=self.service, instance=self.instance)
        self.bus.queryable("control", self._on_control, service=self.service, instance=self.instance)
        if self.core.watch_services:
            self._has_triggers = True  # a vanished instance must be handled at once
            self.bus.watch_alive(self._on_alive)
        self.bus.declare_alive(self.service, self.instance)

    def _on_trigger(self, _item: Received[Any]) -> None:
        if self.lifecycle is not Lifecycle.RUNNING or self._stop.is_set():
            return
        with self._step_lock:
            now = self.clock.now_ns()
            self._trigger_steps += 1
            self._step_once(now)
            wake = self.core.next_wakeup_ns(now)
        # Wake the loop only if the step moved the core's deadline before the one the loop sleeps
        # until: at 1000 Hz a poke per trigger costs two thread switches a frame for nothing. A
        # core that runs only on triggers needs no loop step after one at all (it would be empty).
        sleeping_until = self._loop_wake_ns
        if wake is not None and (sleeping_until is None or wake < sleeping_until):
            self.waker.poke()

    def _on_alive(self, service: str, instance: str, alive: bool) -> None:
        if service in self.core.watch_services:
            with self._pending_lock:
                self._alive_events.append((service, instance, alive))
            self.waker.poke()

    # -- queryables (Zenoh threads) -------------------------------------

    def _on_status(self, _request: Message | None, parameters: str) -> Status:
        # ``status?params`` also carries the parameters: read-only, so anyone may ask (the
        # recorder takes them for each file; ``params.get`` is a control op, refused to it on a
        # secured rig).
        return self.status(with_params="params" in (p.split("=", 1)[0] for p in parameters.split(";")))

    def status(self, with_params: bool = False) -> Status:
        now = self.clock.now_ns()
        rates = {f"in:{n}": s.rate.rate_hz(now) for n, s in self._subs.items()}
        rates.update({f"out:{n}": p.rate.rate_hz(now) for n, p in self._pubs.items()})
        counters = self.bus.counters.snapshot()
        counters.update(self.counters.snapshot())
        counters.update(self.core.counters.snapshot())
        for n, s in self._subs.items():
            counters[f"in:{n}:received"] = s.received
            counters[f"in:{n}:rejected"] = s.rejected
        for n, p in self._pubs.items():
            counters[f"out:{n}:sent"] = p.seq
        for n, b in self._background.items():
            counters[f"out:{n}:dropped"] = b.dropped
        counters["loop:wakeups"] = self._loop_wakeups
        counters["loop:steps"] = self._loop_steps
        counters["trigger:steps"] = self._trigger_steps
        return Status(
            service=self.service,
            instance=self.instance,
            version=VERSION,
            schema_hash=build_schema_hash(),
            lifecycle=self.lifecycle,
            host=socket.gethostname(),
            pid=os.getpid(),
            uptime_s=(now - self.started_ns) / 1e9,
            rates_hz=rates,
            counters=counters,
            last_error=self.core.last_error or self.last_error,
            detail={
                **self.core.status_detail(),
                "rates": self._topic_rates(now),
                **({"params": self.core.params.as_dict()} if with_params else {}),
            },
        )

    def _topic_rates(self, now_ns: int) -> dict[str, dict[str, Any]]:
        running_for = None if self._running_ns is None else now_ns - self._running_ns
        published = ((t, key, self._pubs[name].rate) for name, (t, key) in self._pub_keys.items())
        return topic_rates(published, now_ns, running_for)

    def _on_control(self, request: Message | None, _params: str) -> ControlReply:
        if not isinstance(request, ControlRequest):
            return ControlReply(ok=False, error="a control query needs a ControlRequest payload")
        pending = _Pending(request, Future())
        with self._pending_lock:
            self._pending.append(pending)
        self.waker.poke()
        try:
            return pending.future.result(timeout=2.0)
        except FutureTimeout:
            return ControlReply(ok=False, error="the service did not answer within 2 s")

    # -- loop thread -----------------------------------------------------

    def _handle(self, request: ControlRequest, now_ns: int) -> ControlReply:
        op, args = request.op, request.args
        try:
            if op == "params.get":
                return ControlReply(ok=True, result=self.core.params.as_dict())
            if op == "params.set":
                self.core.check_params(dict(args), now_ns)
                changed = self.core.params.update(args, where=f"{self.service}")
                if changed:
                    self.core.params_changed(changed)
                    self.publish_params(changed, request.origin or "bus")
                return ControlReply(ok=True, result={"changed": changed})
            return ControlReply(ok=True, result=self.core.control(op, args, now_ns))
        except (ControlError, ConfigError) as exc:
            self.counters.add("control_refused")
            return ControlReply(ok=False, error=str(exc))
        except Exception as exc:
            log.exception("control %s failed", op)
            self.last_error = f"control {op}: {type(exc).__name__}: {exc}"
            return ControlReply(ok=False, error=self.last_error)

    def _publish_starting_params(self) -> None:
        heard = self._params_pub.pub.matched()
        self.publish_params(self.core.params.as_dict(), "config")
        if not heard:
            # A recorder that starts after this service (the box's platform before the PC), or
            # whose subscription reached this session late (a loaded host: the demo's recording
            # once had no parameters of a service), would never see them: say them again then.
            def heard_late() -> None:
                self._params_heard_late.set()
                self.waker.poke()

            self._params_listener = self._params_pub.pub.on_match(heard_late)

    def _say_params_again_if_heard_late(self) -> None:
        if not self._params_heard_late.is_set():
            return
        self._params_heard_late.clear()
        listener, self._params_listener = self._params_listener, None
        if listener is not None:
            with contextlib.suppress(Exception):
                listener.undeclare()  # once is enough: later parameter changes go out anyway
        self.publish_params(self.core.params.as_dict(), "config")

    def publish_params(self, changed: dict[str, Any], source: str) -> None:
        self._params_pub.put(
            ParamChange(
                service=self.service,
                instance=self.instance,
                changed=changed,
                params=self.core.params.as_dict(),
                source=source,
            )
        )

    def _publish(self, outputs: list[tuple[str, Message]]) -> None:
        # A put that raises (a closed session, a message the codec refuses) is counted and
        # logged; it must never end the loop that runs the core (the platform's watchdog).
        for name, msg in outputs:
            try:
                self._pubs[name].put(msg)
            except Exception as exc:
                self.counters.add("publish_errors")
                self.last_error = f"publish {name}: {type(exc).__name__}: {exc}"
                if self._publish_log.should_log(name):
                    log.exception("%s: publishing %s failed", self.service, name)

    # -- calls to other services (worker thread) ------------------------

    def _send_calls(self) -> None:
        calls = self.core.take_calls()
        if not calls:
            return
        if self._call_worker is None:
            self._call_worker = threading.Thread(target=self._call_loop, name=f"{self.service}-calls", daemon=True)
            self._call_worker.start()
        with self._calls_lock:
            self._calls_in_flight += len(calls)
        for call in calls:
            self._calls.put(call)

    def _call_loop(self) -> None:
        while (call := self._calls.get()) is not None:
            result = self._make_call(call)
            with self._calls_lock:
                self._call_results.append(result)
                self._calls_in_flight -= 1
            self.waker.poke()

    def _make_call(self, call: Call) -> CallResult:
        request = ControlRequest(op=call.op, args=call.args, origin=f"{self.service}/{self.instance}")
        try:
            res = self.bus.query("control", request, call.timeout_s, service=call.service, instance=call.instance)
        except Exception as exc:  # a closed session or a bad name: a result, never a dead worker
            return CallResult(call, ok=False, answered=False, error=f"{type(exc).__name__}: {exc}")
        if not res.replies:
            why = "; ".join(e for _, e in res.errors) or f"no answer within {call.timeout_s:g} s"
            return CallResult(call, ok=False, answered=False, error=f"{call.service}/{call.instance}: {why}")
        reply = res.replies[0][1]
        return CallResult(call, ok=reply.ok, answered=True, error=reply.error, result=dict(reply.result))

    def _calls_busy(self) -> bool:
        with self._calls_lock:
            return self._calls_in_flight > 0 or bool(self._call_results)

    def _results_waiting(self) -> bool:
        with self._calls_lock:
            return bool(self._call_results)

    def _finish_calls(self, timeout_s: float) -> None:
        """Make the calls still queued (e.g. those of stop()), waiting at most ``timeout_s``."""
        if self._call_worker is None:
            return
        self._calls.put(None)
        self._call_worker.join(timeout_s)

    def _fill_inbox(self) -> None:
        for name, sub in self._subs.items():
            if sub.pull:
                continue  # taken when the core looks at it
            if sub.mode == "latest":
                item = sub.take_latest()
                if item is not None:
                    self.inbox.put_latest(name, item)
            else:
                items = sub.drain()
                if items:
                    self.inbox.put_queued(name, items)
        with self._calls_lock:
            results, self._call_results = self._call_results, []
        self.inbox.put_call_results(results)

    def _run_controls(self, now_ns: int) -> bool:
        """Apply pending control requests and liveliness changes; True if there were any."""
        self._say_params_again_if_heard_late()
        with self._pending_lock:
            pending, self._pending = self._pending, []
            alive, self._alive_events = self._alive_events, []
        for service, instance, is_alive in alive:
            self.core.alive_changed(service, instance, is_alive, now_ns)
        for p in pending:
            p.future.set_result(self._handle(p.request, now_ns))
        if pending:
            self._publish(self.core.take_outputs())
            self._send_calls()
        return bool(pending or alive)

    def request_stop(self) -> None:
        self._stop.set()
        self.waker.poke()

    def _go_realtime(self) -> None:
        # Only now, once started: the start-up work (imports done, but the bus's first
        # exchanges, the first publications) at real-time priority starved the router and the
        # recorder on two cores, and the recording lost a service's first messages.
        priority = self.core.realtime_priority if self._realtime else 0
        if priority <= 0:
            return
        why = use_realtime_priority(priority)
        if why:
            log.warning("%s: normal priority, not real-time (SCHED_FIFO %d): %s", self.service, priority, why)
        else:
            log.info("%s: real-time scheduling, SCHED_FIFO priority %d", self.service, priority)

    # Both waits end as soon as their answer is in (a few ms on a quiet machine); the bounds are
    # for a loaded host, where the demo's recording once missed the platform's starting
    # parameters (CI, two cores shared with a headless browser test).
    RECORDER_ALIVE_S = 2.0
    RECORDER_MATCH_S = 5.0

    def _await_recorder(self) -> None:
        """If a recorder runs, wait (a little) until its subscription has reached this session.

        A freshly opened session learns of the subscribers already on the rig a moment after it
        is up; what it publishes before then is lost to them. The starting parameters and the
        first frames belong in the recording, so they wait for the recorder, never for long.
        """
        if self.service == "recorder":
            return
        try:
            if not any(service == "recorder" for service, _ in self.bus.alive(self.RECORDER_ALIVE_S)):
                return
        except Exception:  # no answer about liveliness: start as before
            return
        if not wait_until(self._params_pub.pub.matched, self.RECORDER_MATCH_S, interval_s=0.005):
            log.warning("%s: no word of the recorder's subscription in %.0f s", self.service, self.RECORDER_MATCH_S)

    def run(self, ready: Callable[[], None] | None = None) -> int:
        """Run until asked to stop; returns a process exit code."""
        self._declare()
        self._await_recorder()
        self._publish_starting_params()
        self._publish(self.core.start(self.clock.now_ns()))
        self._send_calls()
        self.lifecycle = Lifecycle.RUNNING
        self._running_ns = self.clock.now_ns()
        log.info("%s/%s running on rig %s", self.service, self.instance, self.bus.rig)
        self._go_realtime()
        if ready:
            ready()
        code = 0
        try:
            self._loop()
        finally:
            # However the loop ended (asked to stop, or an exception nobody caught), the core's
            # stop runs: the platform parks there.
            self.lifecycle = Lifecycle.STOPPING
            with self._step_lock:
                try:
                    self._publish(self.core.stop(self.clock.now_ns()))
                    self._send_calls()
                except Exception:
                    log.exception("%s stop failed", self.service)
                self._run_controls(self.clock.now_ns())
            for name, pub in [*self._background.items(), ("params", self._params_pub)]:
                if not pub.flush(timeout_s=1.0):
                    log.warning("%s: the last %s messages were not all sent", self.service, name)
            self._finish_calls(timeout_s=5.0)
        return code or self._exit_code

    def _loop(self) -> None:
        seen = self.waker.version
        while not self._stop.is_set():
            now = self.clock.now_ns()
            wake = self.core.next_wakeup_ns(now)
            timeout_ns = 100_000_000 if wake is None else min(max(wake - now, 0), 100_000_000)
            busy = self._has_triggers or self._pending or self._calls_busy()
            if timeout_ns <= 0:
                seen = self.waker.version
            elif isinstance(self.clock, ManualClock) and not busy:
                self.clock.sleep_until(now + timeout_ns)  # lockstep: jump to the deadline
            else:
                # Wait for the deadline, but wake at once for a control request or a trigger.
                self._loop_wake_ns = now + timeout_ns
                seen = self.waker.wait(seen, timeout_ns / 1e9)
                self._loop_wake_ns = None
            if self._stop.is_set():
                break
            self._loop_wakeups += 1
            with self._step_lock:
                now = self.clock.now_ns()
                handled = self._run_controls(now)
                if wake is not None and now < wake and not handled and not self._results_waiting():
                    continue  # woken early (a trigger moved the deadline); it has not come yet
                self._loop_steps += 1
                self._step_once(now)

    def _step_once(self, now: int) -> None:
        """Fill the inbox, step the core once, publish; the caller holds the step lock."""
        self._fill_inbox()
        try:
            outputs = self.core.step(now, self.inbox)
            self._consecutive_errors = 0
        except Exception as exc:
            self._consecutive_errors += 1
            self.counters.add("step_errors")
            self.last_error = f"step: {type(exc).__name__}: {exc}"
            log.exception("%s step failed", self.service)
            if self._consecutive_errors >= self.STEP_ERRORS_BEFORE_EXIT:
                log.error("%s: %d step failures in a row; exiting", self.service, self._consecutive_errors)
                self._exit_code = 70
                self.request_stop()
            outputs = []
        finally:
            self.inbox.clear_step()
        self._publish(outputs)
        self._send_calls()


def topic_rates(
    published: Iterable[tuple[Topic, str, RateMeter]], now_ns: int, running_for_ns: int | None
) -> dict[str, dict[str, Any]]:
    """Per key a service publishes (relative to the rig): the registry's declared rate next to the
    measured one, and, for a periodic key once the service has run for a whole measuring window
    (``running_for_ns``; None: not running), whether the measured rate is off the declared one.
    Status carries it as ``detail["rates"]``; ``drivesim status`` shows the keys that are off."""
    rates: dict[str, dict[str, Any]] = {}
    for t, key, meter in published:
        window = rate_window_ns(t)
        measured = meter.rate_hz(now_ns, window)
        entry: dict[str, Any] = {"declared_hz": t.rate_hz, "measured_hz": round(measured, 1)}
        if t.rate_hz is not None and running_for_ns is not None and running_for_ns >= window:
            entry["off"] = rate_off(t, measured)
        rates[key] = entry
    return rates


def install_stop_signals(shell_stop: Callable[[], None]) -> None:
    """SIGINT and SIGTERM ask for an orderly stop (the launcher sends SIGTERM)."""

    def handler(signum: int, _frame: object) -> None:
        log.info("signal %s: stopping", signal.Signals(signum).name)
        shell_stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def wait_until(predicate: Callable[[], bool], timeout_s: float, interval_s: float = 0.01) -> bool:
    """Poll ``predicate`` until it holds or the deadline passes (tools and tests)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval_s)


# ------------------------------------------------------------------ process entry points


def build_core(core_cls: type[Core], cfg: Any, instance: str, extra: dict[str, Any] | None = None) -> Core:
    """Validate the service's table of the rig file (plus ``extra`` overrides) and build the core.

    ``cfg`` is a :class:`~drivesim.common.config.RigConfig`; errors name its file and line.
    """
    table = cfg.service_table(core_cls.service)
    table.update(extra or {})
    try:
        params = core_cls.params_type.from_mapping(table, where=f"services.{core_cls.service}")
    except ConfigError as exc:
        raise cfg.error(exc) from None
    return core_cls(params, check_name(instance, "instance"))


def run_core(core: Core, bus: Bus, clock: Clock, ready: Callable[[], None] | None = None, realtime: bool = True) -> int:
    """Run a core on an open bus in this process until SIGINT/SIGTERM; returns the exit code.
    ``ready`` is called once everything is declared on the bus and the core runs. ``realtime``:
    a frame-path core (``realtime_priority``) runs under SCHED_FIFO once it has started."""
    shell = ServiceShell(core, bus, clock, realtime=realtime)
    install_stop_signals(shell.request_stop)
    return shell.run(ready)
