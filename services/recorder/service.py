"""The recorder service: every sample under ``drivesim/<rig>/**`` into MCAP files, byte for byte.

- This module is the shell: it holds the bus, makes the raw subscription to the whole rig
  (registry keys and unknown ones) and feeds the pure :class:`~.core.RecorderCore` from one
  writer thread. The subscription is a FIFO that Zenoh fills on its own threads (no Python runs
  per sample on arrival); the writer thread wakes every ``_TICK_S`` (or at once for a command),
  takes everything waiting and hands it to the core in one step.
- One channel per key. Payloads are kept exactly as they arrived (malformed ones too); a registry
  key's channel carries its message type's JSON Schema, an unknown key's none. Log time is the
  receive time, publish time the Zenoh timestamp, sequence a per-channel counter.
- The open chunk is closed at least every ``flush_interval_s`` and the file synced every
  ``fsync_interval_s``: a crash loses at most about a second. Files are written as
  ``NAME.mcap.part`` and renamed on a clean close; split by size or time.
- Loss is measured, not assumed: each message's own ``seq`` header is followed per key; gaps go to
  status and to the file's closing metadata.
- A write fault (disk full, unwritable folder) stops recording cleanly: the file is cut back to its
  last complete record and stays readable; status shows ``last_error`` and ``write_faults``, and a
  ``fault`` event goes out on ``recorder/events``. The service keeps running; ``start`` retries.
- Leftovers: at start, ``NAME.mcap.part`` files in ``output_dir`` that no live recorder holds (the
  writer keeps an ``flock`` on its ``.part``) are rebuilt with ``recover.recover_leftover``, on a
  background thread once the new file is open; status detail ``recovered_at_start`` says what.
- Control operations: ``start`` (``session_id``, ``participant_id``), ``stop``, ``split``.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import re
import threading
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zenoh

from drivesim.common.bus import Bus
from drivesim.common.clock import SystemClock
from drivesim.common.config import ConfigError, Params, param
from drivesim.common.messages import Message, RecorderEvent
from drivesim.common.runtime import ControlError, Core, Inbox, Output
from drivesim.services.recorder.core import Command, Context, External, Item, RecorderCore, Sample
from drivesim.services.recorder.mcapfile import PART_SUFFIX
from drivesim.services.recorder.recover import Leftover, leftover_parts, recover_leftover

if TYPE_CHECKING:
    from drivesim.services.recorder.lsl_inlets import LslInlets

log = logging.getLogger("drivesim.recorder")

_ID_RE = re.compile(r"^[A-Za-z0-9_\-]*$")
_BATCH = 5000  # samples handed to the core per step (the flush/sync/rotation clocks are looked at after each)
_TICK_S = 0.02  # how often the writer takes what the subscription holds: 50 wake-ups a second, not one per sample
_FIFO = 200_000  # samples the subscription holds (10 s at 20 000 msg/s); when full, Zenoh holds the link back
_SHOWN = 20  # leftovers listed in status per kind (the counters count them all)
MiB = 1024 * 1024


@dataclass
class RecorderParams(Params):
    output_dir: str = param("./runs/", "folder the recordings are written to", live=False)
    autostart: bool = param(True, "record from the moment the service runs (else wait for 'start')", live=False)
    compression: str = param("zstd", "chunk compression", choices=("zstd", "lz4", "none"), live=False)
    chunk_size_bytes: int = param(
        256 * 1024, "close a chunk once it holds this much (uncompressed)", unit="B", min=4096, max=64 * MiB
    )
    flush_interval_s: float = param(
        0.5, "close the open chunk at least this often: what a crash can lose", unit="s", min=0.05, max=1.0
    )
    fsync_interval_s: float = param(2.0, "sync the file to disk this often", unit="s", min=0.1, max=30.0)
    max_file_bytes: int = param(2048 * MiB, "split to a new file at this size", unit="B", min=MiB)
    max_file_s: float = param(600.0, "split to a new file after this long", unit="s", min=1.0, max=86400.0)
    min_free_bytes: int = param(
        64 * MiB, "stop cleanly (a fault) when the disk has less free space than this", unit="B", min=0
    )
    attach: list[str] = param([], "files attached to every recording (rig file, protocol, ...)")
    context_timeout_s: float = param(
        1.0, "how long to wait for live services' parameters at each file start", unit="s", min=0.1, max=10.0
    )
    lsl_inlets: list[str] = param(
        [],
        "names of Lab Streaming Layer streams to record beside the rig (a physiological sensor, an eye "
        "tracker), on channels lsl/<name> with LSL's clock offsets; needs the lsl extra",
        live=False,
    )
    recover_at_start: bool = param(
        True,
        "at start, rebuild the .part files crashed recorders left in output_dir (in the background)",
        live=False,
    )

    def check(self) -> None:
        if not self.output_dir:
            raise ConfigError("needs a folder", "output_dir")


# ---------------------------------------------------------------- the writer thread


class _Done:
    """A command handed to the writer thread, and its answer once the core applied it."""

    def __init__(self, op: str, args: dict[str, Any]) -> None:
        self.done = threading.Event()
        self.command = Command(op, args, on_done=lambda _c: self.done.set())


def _sample(s: zenoh.Sample, recv_ns: int) -> Sample | None:
    if s.kind != zenoh.SampleKind.PUT:
        return None
    ts = s.timestamp
    publish_ns = ts.get_time_as_ntp64().as_nanos() if ts is not None else recv_ns
    return Sample(str(s.key_expr), s.payload.to_bytes(), str(s.encoding), recv_ns, publish_ns)


class RecorderService(Core):
    service = "recorder"
    params_type = RecorderParams

    def __init__(self, params: Params, instance: str = "main") -> None:
        super().__init__(params, instance)
        self.queue: queue.SimpleQueue[Item] = queue.SimpleQueue()  # commands, contexts, LSL samples
        self.bus: Bus | None = None
        self.rig = ""
        self._writer: RecorderCore | None = None
        self._thread: threading.Thread | None = None
        self._sub: Any = None  # the raw subscription (a FIFO the writer thread drains)
        self._events: list[RecorderEvent] = []
        self._events_lock = threading.Lock()
        self._state: dict[str, Any] = {"recording": False, "path": "", "session_id": "", "participant_id": ""}
        self._recovery: dict[str, Any] = {"state": "off", "recovered": [], "unrecovered": [], "live": []}
        self._recovery_lock = threading.Lock()
        self._lsl: LslInlets | None = None

    @property
    def p(self) -> RecorderParams:
        assert isinstance(self.params, RecorderParams)
        return self.params

    def attach(self, bus: Bus) -> None:
        self.bus = bus
        self.rig = bus.rig

    def outputs(self) -> dict[str, Output]:
        return {"events": Output("recorder_events")}

    def start(self, now_ns: int) -> list[tuple[str, Message]]:
        if self.bus is None:
            raise RuntimeError("the recorder needs the bus (run it in a ServiceShell)")
        self._writer = RecorderCore(
            self.p,
            self.rig,
            self.clock or SystemClock(),
            self.counters,
            self.instance,
            on_event=self._on_event,
            request_context=self.gather_context,
        )
        first: _Done | None = None
        if self.p.autostart:
            first = _Done("start", {"reason": "autostart"})
            self.queue.put(first.command)
        self._sub = self.bus.session.declare_subscriber(f"{self.bus.prefix}/**", zenoh.handlers.FifoChannel(_FIFO))
        self._thread = threading.Thread(target=self._run_writer, name="recorder-writer", daemon=True)
        self._thread.start()
        if self.p.lsl_inlets:
            from drivesim.services.recorder.lsl_inlets import LslInlets

            self._lsl = LslInlets(self.p.lsl_inlets, self._on_external)
            self._lsl.start()
        if self.p.recover_at_start:
            self._recovery["state"] = "waiting"
            threading.Thread(
                target=self._recover_leftovers, args=(first,), name="recorder-recover", daemon=True
            ).start()
        return []

    # -- leftovers of crashed recorders (its own thread) -------------------------

    def _run_writer(self) -> None:
        """The one thread that steps the core: what the subscription and the queue hold, in batches."""
        core, sub, q = self._writer, self._sub, self.queue
        assert core is not None
        wall = time.time_ns
        full = False
        while True:
            # Sleep until the next tick, or at once for a command; not at all behind a backlog.
            item: Item | None
            try:
                item = q.get_nowait() if full else q.get(timeout=_TICK_S)
            except queue.Empty:
                item = None
            batch: list[Item] = []
            # Samples first: a command applies after what arrived before it (a stop keeps them).
            deletes = 0
            while len(batch) < _BATCH:
                s = sub.try_recv()
                if s is None:
                    break
                got = _sample(s, wall())
                if got is None:
                    deletes += 1
                else:
                    batch.append(got)
            full = len(batch) + deletes >= _BATCH
            if deletes:
                self.counters.add("deletes_ignored", deletes)
            while item is not None:
                batch.append(item)
                try:
                    item = q.get_nowait()
                except queue.Empty:
                    item = None
            if core.step(batch):
                return

    def _on_event(self, event: RecorderEvent) -> None:
        # From the writer thread: the event goes out on the next step; status reads the state.
        with self._events_lock:
            self._events.append(event)
        if self._writer is not None:
            self._state = self._writer.state()
            if self._writer.last_error:
                self.last_error = self._writer.last_error

    def _recover_leftovers(self, first: _Done | None) -> None:
        """Rebuild the ``.part`` files no live recorder holds; a bad one is reported, never fatal."""
        if first is not None:
            first.done.wait(10.0)  # the new session's file opens first: recovery never delays it
        self._recovery["state"] = "running"
        folder = Path(self.p.output_dir)
        try:
            parts = leftover_parts(folder) if folder.is_dir() else []
        except OSError as exc:
            parts = []
            self.counters.add("leftovers_failed")
            log.error("cannot look for leftover recordings in %s: %s", folder, exc)
        own = list(self._writer.files) if self._writer else []
        for part in parts:
            if str(part)[: -len(PART_SUFFIX)] in own:
                continue  # this recorder's own open file (locked, so it would be skipped anyway)
            try:
                result = recover_leftover(part)
            except Exception as exc:  # recover_leftover reports bad files itself; this is a bug
                log.exception("recovering %s failed", part)
                result = Leftover(part, "failed", error=f"{type(exc).__name__}: {exc}")
            self._note_leftover(result)
        self._recovery["state"] = "done"

    def _note_leftover(self, result: Leftover) -> None:
        r, name = result.report, result.source.name
        if result.state == "recovered" and r is not None:
            self.counters.add("leftovers_recovered")
            kind = "recovered"
            log.info(
                "recovered leftover %s into %s: %d messages kept on %d channels, %d bytes of cut-off tail dropped%s",
                result.source,
                r.output,
                r.messages,
                r.channels,
                r.bytes_dropped,
                f"; damaged, source kept as {result.kept_as.name}" if r.damaged and result.kept_as else "",
            )
            for problem in r.problems:
                log.info("  %s: %s", name, problem)
            if result.error:
                log.warning("leftover %s: %s", result.source, result.error)
        elif result.state in ("unrecoverable", "failed"):
            self.counters.add(f"leftovers_{result.state}")
            kind = "unrecovered"
            text = f"leftover {result.source} not recovered: {result.error}"
            if result.kept_as is not None:
                text += f"; kept as {result.kept_as.name}"
            log.error("%s", text)
            self.last_error = text
        elif result.state == "live":
            self.counters.add("leftovers_live")
            kind = "live"
            log.info("left %s alone: another recorder is writing it", name)
        else:  # empty (nothing to recover, or a file another recorder is just creating) or gone
            log.info("left %s alone: %s", name, "empty, nothing written yet" if result.state == "empty" else "gone")
            return
        with self._recovery_lock:
            shown = self._recovery[kind]
            if len(shown) < _SHOWN:
                shown.append(result.as_dict() if kind != "live" else str(result.source))

    def _on_external(self, key: str, log_ns: int, publish_ns: int, payload: bytes, meta: dict[str, str]) -> None:
        self.queue.put(External(key, log_ns, publish_ns, payload, meta))

    def step(self, now_ns: int, inbox: Inbox) -> list[tuple[str, Message]]:
        return self.take_outputs()

    def take_outputs(self) -> list[tuple[str, Message]]:
        with self._events_lock:
            events, self._events = self._events, []
        return [("events", e) for e in events]

    def control(self, op: str, args: dict[str, Any], now_ns: int) -> dict[str, Any]:
        if op == "start":
            ids = {}
            for name in ("session_id", "participant_id"):
                value = args.get(name, "")
                if not isinstance(value, str) or not _ID_RE.match(value):
                    raise ControlError(f"{name} must be letters, digits, '-' or '_', got {value!r}")
                ids[name] = value
            unknown = set(args) - set(ids)
            if unknown:
                raise ControlError(f"start takes session_id and participant_id, not {', '.join(sorted(unknown))}")
            return self._submit("start", ids)
        if op in ("stop", "split"):
            return self._submit(op, {})
        raise ControlError(f"unknown operation {op!r}; the recorder knows start, stop, split")

    def _submit(self, op: str, args: dict[str, Any], wait_s: float = 1.5) -> dict[str, Any]:
        """Hand a command to the writer thread (in order with the samples) and wait for its answer."""
        cmd = _Done(op, args)
        self.queue.put(cmd.command)
        if wait_s <= 0:
            return {}
        if not cmd.done.wait(wait_s):
            # A backlog of samples ahead of it: it will still be applied, in order.
            return {"pending": True, "queue_depth": self._depth()}
        if cmd.command.error:
            raise ControlError(cmd.command.error)
        return cmd.command.result

    def _depth(self) -> int:
        """Commands, contexts and LSL samples waiting for the writer thread (Zenoh's FIFO has no length)."""
        return self.queue.qsize()

    def stop(self, now_ns: int) -> list[tuple[str, Message]]:
        if self._lsl is not None:
            self._lsl.stop()
        if self._thread is not None and self._thread.is_alive():
            cmd = _Done("quit", {"reason": "service stopping"})
            self.queue.put(cmd.command)
            if not cmd.done.wait(20.0):
                log.error("the writer did not finish within 20 s; the .part file is left for 'drivesim recover'")
        if self._sub is not None:
            with contextlib.suppress(Exception):
                self._sub.undeclare()
        return self.take_outputs()

    # -- called from the writer thread -----------------------------------------

    def gather_context(self, file_token: int) -> None:
        """Ask every live service for its parameters, off the writer thread; the answer joins the file."""
        threading.Thread(target=self._gather, args=(file_token,), name="recorder-context", daemon=True).start()

    def _gather(self, file_token: int) -> None:
        bus = self.bus
        if bus is None:
            return
        params: dict[str, Any] = {}
        attachments: list[tuple[str, bytes]] = []
        try:
            for service, instance in bus.alive(timeout_s=self.p.context_timeout_s):
                if (service, instance) == (self.service, self.instance) or service == "router":
                    continue  # asking ourselves would wait on our own loop
                # Through status (anyone may ask it), not the params.get control op, which a
                # secured rig grants only to the experiment, the operator and the viewer.
                res = bus.query(
                    "status", timeout_s=self.p.context_timeout_s, parameters="params", service=service,
                    instance=instance,
                )  # fmt: skip
                for _key, reply in res.replies:
                    if isinstance(reply.detail.get("params"), dict):
                        params[f"{service}/{instance}"] = reply.detail["params"]
                if service == "physics":
                    track = _track_file(str(params.get(f"{service}/{instance}", {}).get("track", "")))
                    if track is not None:
                        attachments.append((f"track-{instance}-{track.name}", track.read_bytes()))
        except Exception as exc:  # the context is a courtesy: never let it hurt the recording
            self.counters.add("context_errors")
            log.warning("could not gather the live services' parameters: %s", exc)
        self.queue.put(Context(file_token, params, attachments))

    def status_detail(self) -> dict[str, Any]:
        w = self._writer
        detail: dict[str, Any] = dict(self._state)
        detail["queue_depth"] = self._depth()
        if w is not None:
            trackers = dict(w.trackers)  # a copy: the writer thread adds keys
            detail["lost"] = sum(t.lost for t in trackers.values())
            detail["channels"] = {
                k[len(self.bus.prefix) + 1 :] if self.bus else k: {
                    "received": t.received,
                    "last_seq": t.last_seq if t.last_seq is not None else -1,
                    "lost": t.lost,
                    "gaps": t.gaps,
                    "restarts": t.restarts,
                }
                for k, t in trackers.items()
            }
            detail["files"] = list(w.files[-5:])
        if self._lsl is not None:
            detail["lsl_inlets"] = {name: dict(st) for name, st in self._lsl.state.items()}
        with self._recovery_lock:
            detail["recovery_at_start"] = self._recovery["state"]
            detail["recovered_at_start"] = list(self._recovery["recovered"])
            detail["unrecovered_at_start"] = list(self._recovery["unrecovered"])
            detail["live_partials_skipped"] = list(self._recovery["live"])
        return detail


def _track_file(track: str) -> Path | None:
    """The physics service's track: its own file, or the shipped study highway when unset."""
    if track:
        path = Path(track)
        return path if path.is_file() else None
    try:
        shipped = resources.files("drivesim.common.world") / "tracks" / "study_highway.toml"
        return Path(str(shipped)) if shipped.is_file() else None
    except (ModuleNotFoundError, OSError):
        return None
