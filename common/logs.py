"""Logging set-up shared by every drivesim process: one line per record, naming the process."""

from __future__ import annotations

import atexit
import logging
import logging.handlers
import os
import queue
import sys

# Records waiting for the writer thread of a service; beyond this they are dropped and counted
# (a burst of warnings must not grow without bound, nor block the thread that logs).
LOG_QUEUE = 2000


class _DroppingQueueHandler(logging.handlers.QueueHandler):
    """Hands records to the writer thread; never blocks: when the queue is full the record is
    dropped, and the count of dropped records goes out with the next one that fits."""

    def __init__(self, q: queue.Queue[logging.LogRecord]) -> None:
        super().__init__(q)
        self.dropped = 0

    def enqueue(self, record: logging.LogRecord) -> None:
        try:
            if self.dropped:
                record.msg = f"{record.msg} [{self.dropped} earlier log records dropped: the log writer fell behind]"
            self.queue.put_nowait(record)
            self.dropped = 0
        except queue.Full:
            self.dropped += 1


class _Writer(logging.handlers.QueueListener):
    """The writer thread; at exit it writes what waits, for at most ``EXIT_FLUSH_S``."""

    EXIT_FLUSH_S = 5.0

    def finish(self) -> None:
        thread = self._thread
        if thread is None:
            return
        try:
            self.queue.put(self._sentinel, timeout=self.EXIT_FLUSH_S)  # type: ignore[attr-defined]
        except queue.Full:
            return  # stderr does not drain: exit without the rest
        thread.join(self.EXIT_FLUSH_S)
        self._thread = None


def setup_logging(name: str, level: str | None = None, background: bool = False) -> None:
    """``background``: records are written to stderr by a thread of their own. For the services:
    a write to stderr can block for a long time (a pipe its reader does not drain, a file while
    the kernel throttles dirty pages under a recorder's load), and a real-time loop that logs
    must not wait for it."""
    chosen = (level or os.environ.get("DRIVESIM_LOG", "INFO")).upper()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"%(asctime)s {name} %(levelname)s %(message)s", "%H:%M:%S"))
    root = logging.getLogger()
    root.setLevel(getattr(logging, chosen, logging.INFO))
    if not background:
        root.handlers[:] = [handler]
        return
    records: queue.Queue[logging.LogRecord] = queue.Queue(LOG_QUEUE)
    listener = _Writer(records, handler, respect_handler_level=False)
    listener.start()
    front = _DroppingQueueHandler(records)

    def finish() -> None:  # at exit: what was logged is written, and what was dropped is said
        listener.finish()
        if front.dropped:
            note = f"{front.dropped} log records dropped: the log writer fell behind"
            handler.handle(logging.makeLogRecord({"levelno": logging.WARNING, "levelname": "WARNING", "msg": note}))

    atexit.register(finish)
    root.handlers[:] = [front]
