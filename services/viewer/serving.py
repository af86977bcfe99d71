"""An asyncio websocket/HTTP server on a thread of its own, as both viewer pages run theirs."""

from __future__ import annotations

import asyncio
import contextlib
import threading
from abc import ABC, abstractmethod
from typing import Any


class ThreadedServer(ABC):
    """Runs :meth:`_serve` in an event loop on a daemon thread. :meth:`start` returns once it
    listens (``port`` set) or raises saying why not; :meth:`stop` ends it. A subclass's
    ``_serve`` sets ``self.port`` and ``self._ready``, then awaits ``self._stopped``."""

    thread_name = "viewer-server"
    what = "the server"  # for errors: "the driver view cannot listen on ..."

    def __init__(self, host: str, port: int) -> None:
        self.host = host
        self.requested_port = port
        self.port = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._server: Any = None
        self._stopped: asyncio.Event

    def start(self, timeout_s: float = 10.0) -> None:
        self._thread = threading.Thread(target=self._run, name=self.thread_name, daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError(f"{self.what}'s server did not start")
        if self._error is not None:
            raise RuntimeError(f"{self.what} cannot listen on {self.host}:{self.requested_port}: {self._error}")

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._serve())
        except BaseException as exc:  # reaches start() through _error
            self._error = exc
            self._ready.set()
        finally:
            loop.close()

    @abstractmethod
    async def _serve(self) -> None:
        """Listen, set ``port`` and ``_ready``, serve until ``_stopped`` is set."""

    def stop(self) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._stopped.set)
        if self._thread is not None:
            self._thread.join(5.0)
