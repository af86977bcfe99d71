"""The recorder's core: samples in, MCAP files out. No bus, no threads, no clock of its own.

The service shell (service.py) holds the bus: it makes the raw subscription to the whole rig,
turns each Zenoh sample into a :class:`Sample`, and hands the core batches of inputs —
samples, LSL samples (:class:`External`), live services' parameters (:class:`Context`) and
control commands (:class:`Command`) — through :meth:`RecorderCore.step`, in order, from one
thread. The core owns the open file: channels per key, sequence tracking, the flush / fsync /
rotation clocks (read from the injected :class:`~drivesim.common.clock.Clock`), and faults. What
it needs from outside goes out through injected callables: ``on_event`` (a recorder event to
publish) and ``request_context`` (ask the live services for their parameters for this file).

Per message it does only what a sample needs: a dict lookup for the key (its registry entry,
whether it is recorded, its sequence tracker), the ``seq`` header (read without decoding the
rest) and the writer's ``add_message``. Counts are kept in plain integers and handed to the
shared counters once per step.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivesim.common.bus import Counters
from drivesim.common.clock import Clock
from drivesim.common.messages import RecorderEvent, RecorderEventKind, build_schema_hash
from drivesim.common.messages.base import read_seq
from drivesim.common.topics import Topic, find
from drivesim.common.version import VERSION
from drivesim.services.recorder.mcapfile import PART_SUFFIX, Channel, RecordingFile, SeqTracker

log = logging.getLogger("drivesim.recorder")

MSGPACK = "application/msgpack"


# ---------------------------------------------------------------- inputs


@dataclass(slots=True)
class Sample:
    """One PUT from the bus, as the shell received it."""

    key: str
    payload: bytes
    encoding: str  # the Zenoh encoding string
    recv_ns: int  # wall clock at receive: the MCAP log time
    publish_ns: int  # the Zenoh timestamp (else the receive time): the MCAP publish time


@dataclass
class External:
    """A message from outside the bus (an LSL inlet) for its own channel."""

    key: str
    log_ns: int
    publish_ns: int
    payload: bytes
    meta: dict[str, str]


@dataclass
class Command:
    """A control operation (start, stop, split, quit); ``done`` is set once it is applied."""

    op: str
    args: dict[str, Any] = field(default_factory=dict)
    result: dict[str, Any] = field(default_factory=dict)
    error: str = ""
    on_done: Callable[[Command], None] | None = None

    def finish(self, result: dict[str, Any] | None = None, error: str = "") -> None:
        self.result = result or {}
        self.error = error
        if self.on_done is not None:
            self.on_done(self)


@dataclass
class Context:
    """Parameters of the live services, gathered by the shell, for one file."""

    file_token: int
    params: dict[str, Any]
    attachments: list[tuple[str, bytes]]


Item = Sample | External | Command | Context


@dataclass(slots=True)
class _Key:
    """What the core knows of one key across files (the registry lookup is done once)."""

    topic: Topic | None
    recorded: bool
    msgpack: bool
    channel: Channel | None = None  # in the open file
    file_token: int = 0  # the file ``channel`` belongs to


class RecorderCore:
    """Owns the open recording. ``step(items)`` applies a batch of inputs, then the file's clocks."""

    def __init__(
        self,
        params: Any,  # RecorderParams
        rig: str,
        clock: Clock,
        counters: Counters,
        instance: str = "main",
        on_event: Callable[[RecorderEvent], None] = lambda e: None,
        request_context: Callable[[int], None] = lambda token: None,
    ) -> None:
        self.p = params
        self.rig = rig
        self.clock = clock
        self.counters = counters
        self.instance = instance
        self.on_event = on_event
        self.request_context = request_context
        self.file: RecordingFile | None = None
        self.file_token = 0
        self.session_id = ""
        self.participant_id = ""
        self.part = 0
        self.trackers: dict[str, SeqTracker] = {}
        self.files: list[str] = []
        self.next_flush_ns = 0
        self.next_fsync_ns = 0
        self.next_space_check_ns = 0
        self.opened_ns = 0
        self.fault_text = ""
        self.last_error = ""
        self._keys: dict[tuple[str, str], _Key] = {}
        # Per-step counts, handed to ``counters`` at the end of each step (one lock, not one per message).
        self._written = 0
        self._not_recording = 0
        self._not_recorded = 0
        self._unknown = 0
        self._gaps = 0

    # -- the one entry point ---------------------------------------------------

    def step(self, items: Iterable[Item]) -> bool:
        """Apply ``items`` in order, then flush / sync / split as due. True once ``quit`` is applied."""
        quit_ = False
        record = self._record
        for item in items:
            if type(item) is Sample:
                record(item)
            elif isinstance(item, Command):
                if self._command(item):
                    quit_ = True
                    break
            elif isinstance(item, Context):
                self._context(item)
            elif isinstance(item, External):
                self._record_external(item)
        self._publish_counts()
        if not quit_:
            self._maintain()
        return quit_

    def next_due_ns(self) -> int | None:
        """When the open file next needs the core (its flush deadline); None when not recording."""
        return self.next_flush_ns if self.file is not None else None

    def _publish_counts(self) -> None:
        c = self.counters
        for name, n in (
            ("messages_written", self._written),
            ("not_recording", self._not_recording),
            ("not_recorded", self._not_recorded),
            ("unknown_key_messages", self._unknown),
            ("seq_gaps", self._gaps),
        ):
            if n:
                c.add(name, n)
        self._written = self._not_recording = self._not_recorded = self._unknown = self._gaps = 0

    # -- commands ---------------------------------------------------------------

    def _command(self, cmd: Command) -> bool:
        try:
            if cmd.op == "start":
                if self.file is not None:
                    self._close("restarted with new ids", RecorderEventKind.STOPPED)
                self.session_id = cmd.args.get("session_id", "")
                self.participant_id = cmd.args.get("participant_id", "")
                self.trackers = {}
                self.part = 0
                path = self._open(RecorderEventKind.STARTED, cmd.args.get("reason", "start requested"))
                cmd.finish({"recording": path is not None, "path": str(path or "")}, "" if path else self.fault_text)
            elif cmd.op == "stop":
                closed = self._close(cmd.args.get("reason", "stop requested"), RecorderEventKind.STOPPED)
                cmd.finish({"recording": False, "path": str(closed or ""), "lost": self.lost_total()})
            elif cmd.op == "split":
                if self.file is None:
                    cmd.finish(error="not recording")
                else:
                    closed, opened = self._split("split requested")
                    cmd.finish({"closed": str(closed or ""), "path": str(opened or "")})
            elif cmd.op == "quit":
                self._close(cmd.args.get("reason", "service stopping"), RecorderEventKind.STOPPED)
                cmd.finish({})
                return True
            else:
                cmd.finish(error=f"unknown writer command {cmd.op}")
        except Exception as exc:  # never leave a caller waiting
            log.exception("recorder command %s failed", cmd.op)
            cmd.finish(error=f"{type(exc).__name__}: {exc}")
        return False

    # -- messages ---------------------------------------------------------------

    def _key(self, key: str, encoding: str) -> _Key:
        k = self._keys.get((key, encoding))
        if k is None:
            topic = find(self.rig, key)
            recorded = topic is None or topic.recorded
            k = self._keys[(key, encoding)] = _Key(topic, recorded, encoding.startswith(MSGPACK))
        return k

    def _record(self, s: Sample) -> None:
        f = self.file
        if f is None:
            self._not_recording += 1
            return
        k = self._key(s.key, s.encoding)
        if not k.recorded:
            self._not_recorded += 1
            return
        tracker = self.trackers.get(s.key)
        if tracker is None:
            tracker = self.trackers[s.key] = SeqTracker()
        if tracker.see(read_seq(s.payload) if k.msgpack else None):
            self._gaps += 1
        if k.topic is None:
            self._unknown += 1
        try:
            ch = k.channel
            if ch is None or k.file_token != self.file_token:
                ch = f.channel(s.key, s.encoding, k.topic, self.rig)
                if ch.zenoh_encoding == s.encoding:  # else counted as a mismatch at every message
                    k.channel, k.file_token = ch, self.file_token
            f.add(ch, s.recv_ns, s.publish_ns, s.payload)
        except OSError as exc:
            self._fault(exc)
            return
        self._written += 1

    def _record_external(self, item: External) -> None:
        if self.file is None:
            self._not_recording += 1
            return
        try:
            ch = self.file.channel(item.key, "application/json", None, self.rig, item.meta)
            self.file.add(ch, item.log_ns, item.publish_ns, item.payload)
        except OSError as exc:
            self._fault(exc)
            return
        self.counters.add("lsl_samples_written")

    def _maintain(self) -> None:
        if self.file is None:
            return
        now = self.clock.now_ns()
        try:
            if now >= self.next_flush_ns:
                self.file.flush()
                self.next_flush_ns = now + int(self.p.flush_interval_s * 1e9)
            if now >= self.next_fsync_ns:
                self.file.fsync()
                self.next_fsync_ns = now + int(self.p.fsync_interval_s * 1e9)
        except OSError as exc:
            self._fault(exc)
            return
        if now >= self.next_space_check_ns:
            self.next_space_check_ns = now + 500_000_000
            free = _free_bytes(self.file.path.parent)
            if free is not None and free < self.p.min_free_bytes:
                self._fault_clean(f"disk almost full: {free} bytes free < min_free_bytes {self.p.min_free_bytes}")
                return
        if self.file.size_bytes >= self.p.max_file_bytes:
            self._split(f"size reached {self.file.size_bytes} bytes")
        elif now - self.opened_ns >= self.p.max_file_s * 1e9:
            self._split(f"file open for {self.p.max_file_s:g} s")

    # -- files ----------------------------------------------------------------

    def _name(self) -> Path:
        folder = Path(self.p.output_dir)
        stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(self.clock.wall_ns() / 1e9))
        ids = "_".join(x for x in (self.session_id or "session", self.participant_id) if x)
        n = 0
        while True:
            suffix = f"-{n}" if n else ""
            path = folder / f"{stamp}_{ids}_{self.part:03d}{suffix}.mcap"
            if not path.exists() and not path.with_name(path.name + PART_SUFFIX).exists():
                return path
            n += 1

    def _open(self, kind: RecorderEventKind, reason: str) -> Path | None:
        self.fault_text = ""
        try:
            Path(self.p.output_dir).mkdir(parents=True, exist_ok=True)
            path = self._name()
            f = RecordingFile(path, self.p.chunk_size_bytes, self.p.compression)
        except OSError as exc:
            self._fault(exc, during=f"open a recording in {self.p.output_dir}")
            return None
        self.file = f
        self.file_token += 1
        now = self.clock.now_ns()
        self.opened_ns = now
        self.next_flush_ns = now + int(self.p.flush_interval_s * 1e9)
        self.next_fsync_ns = now + int(self.p.fsync_interval_s * 1e9)
        self.next_space_check_ns = now
        try:
            f.add_metadata("drivesim.session", self._session_metadata())
            for name, data in _read_attachments(self.p.attach, self.counters):
                f.add_attachment(name, data, _media_type(name))
            f.flush()
        except OSError as exc:
            self._fault(exc)
            return None
        self.files.append(str(path))
        self.request_context(self.file_token)
        self.counters.add("files_opened")
        log.info("recording to %s", f.part_path)
        self._emit(kind, str(path), reason)
        return path

    def _session_metadata(self) -> dict[str, Any]:
        return {
            "rig": self.rig,
            "session_id": self.session_id,
            "participant_id": self.participant_id,
            "software_version": VERSION,
            "schema_hash": build_schema_hash(),
            "host": socket.gethostname(),
            "recorder_instance": self.instance,
            "recorder_pid": str(os.getpid()),
            "started_wall_ns": str(self.clock.wall_ns()),
            "file_index": str(self.part),
            "previous_file": self.files[-1] if self.files else "",
            "recorder_params": self.p.as_dict(),
        }

    def _context(self, ctx: Context) -> None:
        if self.file is None or ctx.file_token != self.file_token:
            return  # the file it was gathered for is already closed
        try:
            self.file.add_metadata("drivesim.params", ctx.params)
            for name, data in ctx.attachments:
                self.file.add_attachment(name, data, _media_type(name))
            self.counters.add("file_contexts_written")  # this file has the live services' parameters
        except OSError as exc:
            self._fault(exc)

    def _closing_metadata(self, reason: str) -> dict[str, Any]:
        assert self.file is not None
        return {
            "reason": reason,
            "messages": str(self.file.messages),
            "lost_since_start": str(self.lost_total()),
            "channels": {
                key: {
                    "messages_in_file": ch.messages,
                    "zenoh_encoding": ch.zenoh_encoding,
                    "encoding_mismatches": ch.encoding_mismatches,
                    **self.trackers.get(key, SeqTracker()).as_dict(),
                }
                for key, ch in self.file.channels.items()
            },
            "closed_wall_ns": str(self.clock.wall_ns()),
        }

    def _close(self, reason: str, kind: RecorderEventKind) -> Path | None:
        f = self.file
        if f is None:
            return None
        try:
            f.add_metadata("drivesim.recording_summary", self._closing_metadata(reason))
            path = f.close()
        except OSError as exc:
            self._fault(exc)
            return None
        self.file = None
        self._emit(kind, str(path), reason, f)
        log.info("closed %s (%d messages, %s)", path, f.messages, reason)
        return path

    def _split(self, reason: str) -> tuple[Path | None, Path | None]:
        closed = self._close(reason, RecorderEventKind.SPLIT)
        if closed is None:
            return None, None
        self.part += 1
        return closed, self._open(RecorderEventKind.STARTED, f"continues {closed.name}")

    def lost_total(self) -> int:
        return sum(t.lost for t in self.trackers.values())

    def state(self) -> dict[str, Any]:
        return {
            "recording": self.file is not None,
            "path": str(self.file.path) if self.file else "",
            "session_id": self.session_id,
            "participant_id": self.participant_id,
        }

    def _emit(self, kind: RecorderEventKind, path: str, reason: str, f: RecordingFile | None = None) -> None:
        f = f or self.file
        self.on_event(
            RecorderEvent(
                kind=kind,
                path=path,
                session_id=self.session_id,
                participant_id=self.participant_id,
                reason=reason,
                messages=f.messages if f else 0,
                size_bytes=f.size_bytes if f else 0,
                lost=self.lost_total(),
            )
        )

    # -- faults ---------------------------------------------------------------

    def _fault(self, exc: OSError, during: str = "") -> None:
        """A write failed: end the file at its last complete record and stop recording."""
        f = self.file
        self.file = None
        where = during or f"write {f.part_path if f else self.p.output_dir}"
        kept = f.salvage() if f is not None else None
        text = f"recording stopped: cannot {where}: {exc}"
        if kept is not None:
            text += f"; kept {kept} ({f.messages if f else 0} messages)"
        self._report_fault(text, kept, f)

    def _fault_clean(self, why: str) -> None:
        """Free space ran low: close the file properly while there is still room, then stop."""
        f = self.file
        path = self._close(why, RecorderEventKind.STOPPED)
        if path is not None:
            self._report_fault(f"recording stopped: {why}; closed {path}", path, f)

    def _report_fault(self, text: str, kept: Path | None, f: RecordingFile | None) -> None:
        self.fault_text = text
        self.last_error = text
        self.counters.add("write_faults")
        log.error("%s", text)
        self._emit(RecorderEventKind.FAULT, str(kept or ""), text, f)


def _free_bytes(folder: Path) -> int | None:
    try:
        return shutil.disk_usage(folder).free
    except OSError:
        return None


def _media_type(name: str) -> str:
    if name.endswith(".toml"):
        return "application/toml"
    if name.endswith(".json"):
        return "application/json"
    if name.endswith((".txt", ".md", ".csv")):
        return "text/plain"
    return "application/octet-stream"


def _read_attachments(paths: list[str], counters: Counters) -> list[tuple[str, bytes]]:
    out = []
    env_rig_file = os.environ.get("DRIVESIM_CONFIG")
    for path in [*paths, *([env_rig_file] if env_rig_file else [])]:
        try:
            out.append((Path(path).name, Path(path).read_bytes()))
        except OSError as exc:
            counters.add("attachment_errors")
            log.warning("cannot attach %s: %s", path, exc)
    return out
