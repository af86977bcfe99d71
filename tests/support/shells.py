"""A service shell run in this process for a test: started on a thread of its own, ready before
the test goes on, stopped and joined however the test ends."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

from drivesim.common.runtime import ServiceShell


@contextlib.contextmanager
def running(shell: ServiceShell, ready_s: float = 10.0) -> Iterator[ServiceShell]:
    ready = threading.Event()
    thread = threading.Thread(target=shell.run, kwargs={"ready": ready.set})
    thread.start()
    try:
        assert ready.wait(ready_s), "the shell never said it was running"
        yield shell
    finally:
        shell.request_stop()
        thread.join(10.0)
